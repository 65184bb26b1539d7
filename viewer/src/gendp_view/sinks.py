"""Where a recording goes: a spawned viewer, a running viewer, or an ``.rrd`` file."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import rerun as rr

from gendp_view.blueprint import default_blueprint

APPLICATION_ID = "gendp"


@dataclass(frozen=True)
class Sink:
    """``kind`` spawn: start a local viewer; connect: a viewer at ``target``
    (``rerun+http://HOST:9876/proxy``); save: write the ``.rrd`` file ``target``."""

    kind: Literal["spawn", "connect", "save"]
    target: str = ""


def open_recording(
    sink: Sink, recording_name: str, recording_id: str | None = None
) -> rr.RecordingStream:
    """A new recording stream attached to ``sink``, with the default blueprint."""
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id)
    blueprint = default_blueprint()
    if sink.kind == "save":
        path = Path(sink.target)
        if path.suffix != ".rrd":
            raise ValueError(f"--save {sink.target!r}: the file must end in .rrd")
        path.parent.mkdir(parents=True, exist_ok=True)
        rec.save(path, default_blueprint=blueprint)
    elif sink.kind == "connect":
        rec.connect_grpc(sink.target, default_blueprint=blueprint)
    elif sink.kind == "spawn":
        rec.spawn(default_blueprint=blueprint)
    else:
        raise ValueError(f"unknown sink kind {sink.kind!r} (spawn, connect, save)")
    rec.send_recording_name(recording_name)
    return rec
