"""Distributed-memory volume rendering with shadows (OpenCL + MPI miniapp).

The rendering model is ../shared/MODEL.md, mirrored in docs/model.md; the
algorithm is the paper's (shadow volume: local, face exchange, global).
"""

__version__ = "0.1.0"
