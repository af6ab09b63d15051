"""Under mpiexec, with POCL_CACHE_DIR an empty folder: build each mode's
kernels as the pipeline's build step does (DeviceBlock, ShadowVolume,
make_renderer), list the compiled kernels PoCL wrote, then run the shadow
volume (local, face exchange, global) and two frames of different screen
rectangles, and list them again.  The root writes JSON:
{mode: {"after_build": [...], "after_run": [...]}}.

    mpiexec -n 2 python tests/cold_cache_job.py SCENE.toml OUT.json
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path


def compiled(cache: Path) -> list[str]:
    """PoCL's per-launch-shape binaries: <hash>/<kernel>/<shape>/<kernel>.so."""
    return sorted(str(p.relative_to(cache)) for p in cache.rglob("*.so"))


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    scene_path, out = argv[0], argv[1]
    extra = argv[2:]
    from mpi4py import MPI
    from miniapp.decomposition import decompose
    from miniapp.device import open_device
    from miniapp.device_block import DeviceBlock, DeviceLights
    from miniapp.render import make_renderer, orbit_cameras
    from miniapp.scene import load_scene
    from miniapp.shadow import ShadowVolume
    from miniapp.timing import PhaseTimer
    from miniapp.volume import load_block, open_source

    comm = MPI.COMM_WORLD
    cache = Path(os.environ["POCL_CACHE_DIR"])
    result = {}
    for mode, sets in (("none", []), ("phong", []), ("exact", []),
                       ("shadow", []), ("shadow-sweep", ["shadow.method=sweep"])):
        shading = mode.split("-")[0]
        scene = load_scene(scene_path, [f"render.shading={shading}", *extra, *sets])
        src = open_source(scene.volume)
        info = src.info
        d = decompose(info.dims, comm.size, info.origin, info.spacing, None, ghost=1)
        block = load_block(src, d.blocks[comm.rank])
        rng = scene.transfer_function.range
        dev = open_device()
        db = DeviceBlock.upload(dev, block, scene.transfer_function, rng)
        whole = None
        if shading == "exact":
            from miniapp.decomposition import Block
            b = d.blocks[comm.rank]
            whole = DeviceBlock.upload(dev, load_block(src, Block.whole(b.dims, b.origin, b.spacing)),
                                       scene.transfer_function, rng, tf_points=db.tf_points)
        lights = DeviceLights.upload(dev, scene.lights, db)
        shadow = ShadowVolume(dev, db, scene, d, comm, lights) if shading == "shadow" else None
        renderer = make_renderer(dev, db, scene, shadow=shadow, whole=whole, lights=lights)
        comm.Barrier()
        built = compiled(cache)
        if shadow is not None:
            shadow.compute(PhaseTimer(comm.rank))
        for cam in orbit_cameras(scene.camera, 3)[:2]:
            renderer.render(cam)
        comm.Barrier()
        result[mode] = {"after_build": built, "after_run": compiled(cache)}
        comm.Barrier()
    if comm.rank == 0:
        Path(out).write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
