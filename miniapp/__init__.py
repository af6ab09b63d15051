"""Distributed-memory volume rendering with shadows (OpenCL + MPI miniapp).

The rendering model is ../shared/MODEL.md, mirrored in docs/model.md; the
algorithm is the paper's (shadow volume: local, face exchange, global).
"""

__version__ = "0.1.0"

__all__ = ["InSitu", "__version__"]


def __getattr__(name: str):
    # Lazy: `import miniapp` imports neither pyopencl nor mpi4py.
    if name == "InSitu":
        from .insitu import InSitu
        return InSitu
    raise AttributeError(f"module 'miniapp' has no attribute {name!r}")
