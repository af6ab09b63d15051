"""With POCL_VECTORIZER_REMARKS=1 and POCL_CACHE_DIR an empty folder: build
and warm, one after the other, the kernels a CPU device runs for each
configuration (render_lanes and render_spans in every mode, the march in
spans and the sweep in lanes, with the exact transfer function and with the
table), so that
PoCL compiles each once, in this order, and prints LLVM's optimisation
remarks.  Writes the configurations' labels and kernel names in build order
as JSON, with the device's platform and device versions (its LLVM and
target) and every program's build log; tests/test_vectorised.py reads the
remarks beside them.

    python tests/vectorised_job.py SCENE.toml OUT.json
"""

from __future__ import annotations

import json
import sys


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    scene_path, out = argv[0], argv[1]
    from dataclasses import replace

    import pyopencl as cl
    from mpi4py import MPI
    from miniapp.decomposition import decompose
    from miniapp.device import open_device
    from miniapp.device_block import DeviceBlock, DeviceLights
    from miniapp.render import make_renderer
    from miniapp.scene import load_scene
    from miniapp.shadow import ShadowVolume
    from miniapp.volume import load_block, open_source

    comm = MPI.COMM_WORLD
    dev = open_device()
    src = open_source(load_scene(scene_path).volume)
    info = src.info
    d = decompose(info.dims, 1, info.origin, info.spacing, None, ghost=1)
    block = load_block(src, d.blocks[0])                  # one block, every configuration's
    built = []
    for table in (0, 256):
        tf = "table" if table else "exact"
        db = lights = None                                # one upload per transfer function
        for mode in ("none", "phong", "shadow"):
            scene = load_scene(scene_path, [f"render.shading={mode}",
                                            f"transfer_function.table={table}",
                                            "camera.width=32", "camera.height=24",
                                            "shadow.resolution=[8,8,8]"])
            if db is None:
                db = DeviceBlock.upload(dev, block, scene.transfer_function,
                                        scene.transfer_function.range)
                lights = DeviceLights.upload(dev, scene.lights, db)
            shadow = None
            if mode == "shadow":
                for method in ("march", "sweep"):
                    sc = replace(scene, shadow=replace(scene.shadow, method=method))
                    sv = ShadowVolume(dev, db, sc, d, comm, lights)   # warms its kernels
                    built.append([f"{method}-{tf}", sv.local.kernel.function_name])
                    if method == "march":
                        shadow = sv
            for kernel in ("lanes", "spans"):    # the CPU's default, and --tune's other
                sc = replace(scene, render=replace(scene.render, kernel=kernel))
                r = make_renderer(dev, db, sc, shadow=shadow, lights=lights)   # warms
                built.append([f"{kernel}-{mode}-{tf}", r.kernel_name])
    # each program's build log: clang's warnings there name every loop marked
    # vectorize(enable) that it could not vectorise when the program was built
    logs = [[source, [list(o) for o in opts],
             prg.get_build_info(dev.device, cl.program_build_info.LOG)]
            for (source, opts, _), prg in dev._programs.items()]
    with open(out, "w") as f:   # and the device that compiled them (its LLVM, its target)
        json.dump({"platform": dev.device.platform.version, "device": dev.device.version,
                   "built": built, "logs": logs}, f)
    return 0


if __name__ == "__main__":
    sys.exit(main())
