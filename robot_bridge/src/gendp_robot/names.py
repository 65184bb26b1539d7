"""Camera names of the robot config against a replayed store or the server's checkpoint.

A mismatch is a :class:`CameraNameMismatch` (a ``ValueError``) whose message names the
cameras on each side and how to map them; the CLI prints it without a traceback.
"""

from __future__ import annotations


class CameraNameMismatch(ValueError):
    pass


def check_camera_names(ours: list[str], theirs: list[str], where: str) -> None:
    """Raise unless ``theirs`` (the store's / server's cameras) are exactly ``ours``."""
    if sorted(ours) == sorted(theirs):
        return
    only_ours = [c for c in ours if c not in theirs]
    only_theirs = [c for c in theirs if c not in ours]
    lines = [
        f"camera names differ: the robot config has {ours}, {where} has {theirs}",
        f"  only in the robot config: {only_ours}; only in {where}: {only_theirs}",
    ]
    if len(ours) == len(theirs):
        pairs = ", ".join(f"{a} -> {b}" for a, b in zip(sorted(ours), sorted(theirs)))
        lines.append(
            f"  fix: set `name:` of each camera in the robot config to {where}'s names "
            f"(by sorted order that would be {pairs}; check each serial's view first)"
        )
    else:
        lines.append(
            f"  fix: the robot config needs one camera per {where} camera "
            f"({len(theirs)}, it has {len(ours)})"
        )
    raise CameraNameMismatch("\n".join(lines))
