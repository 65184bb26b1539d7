"""ONNX Runtime sessions on the CPU, set up as the server runs them (fields and policy).

The server interleaves torch and ONNX Runtime stages on the same cores. ONNX Runtime's
worker threads spin after each run by default and take the cores torch's next stage needs.
Measured on 2 cores, 2 threads, demo checkpoint: fields 46 ms / policy 55 ms spinning,
20 / 25 ms not (bench/demo_serving.py). So spinning is off.
"""

from __future__ import annotations

import os


def cpu_session(path: str | os.PathLike[str], threads: int | None = None):
    """An ``onnxruntime.InferenceSession`` of ``path`` on the CPU provider, ``threads``
    intra-op threads (None: ONNX Runtime's default), worker threads not spinning."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    if threads:
        opts.intra_op_num_threads = threads
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
