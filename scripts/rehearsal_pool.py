"""Issue 26 item 3 over several trainings: the evaluations of several
``rehearsal_compare.py`` runs pooled per training source, store and evaluation.

    .venv/bin/python scripts/rehearsal_pool.py reports/rehearsal/insert_pencil-demo-scale-jitter \\
        reports/rehearsal/insert_pencil-demo-scale-jitter-seed1 ... \\
        --out reports/rehearsal/insert_pencil-pooled

One training's evaluation is one sample of a noisy training: the same store and budget
trained with another ``--train-seed`` lands elsewhere. Each run folder's
``eval-SOURCE-EVAL/success.json`` is one training's evaluation (a folder linked from another
run counts once: the evaluations are told apart by where they really lie); the run that
wrote it names its training seed (``train_config.yaml``) and its store (``rig/`` or
``sim_collect.zarr``, again where it really lies). Writes ``POOLED.md`` and ``pooled.json``:
per source, store and evaluation, each training's strict success and the pooled strict
success and GenDP's criterion with Wilson 95% intervals; then, per evaluation, whether the
pooled rig figure lies within the pooled sim figure's interval (the issue's test) and each
within the other's.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))

import rehearsal_compare as rc  # noqa: E402

STORES = {"rig": "rig", "sim": "sim_collect.zarr"}


def trainings(runs: list[Path]) -> dict[tuple[str, str, str], list[dict[str, Any]]]:
    """(source, store, evaluation) -> one entry per training: its seed, its run folder and
    its strict / GenDP counts. Linked evaluation folders count once."""
    seen: set[Path] = set()
    out: dict[tuple[str, str, str], list[dict[str, Any]]] = {}
    for run in runs:
        for path in sorted(run.glob("eval-*-*/success.json")):
            real = path.resolve()
            if real in seen:
                continue
            seen.add(real)
            source, kind = path.parent.name.removeprefix("eval-").split("-", 1)
            if source not in STORES:
                continue
            origin = real.parent.parent
            cfg = origin / "train_config.yaml"
            seed = json.loads(cfg.read_text()).get("seed", 0) if cfg.exists() else 0
            store = (origin / STORES[source]).resolve()
            table = json.loads(real.read_text())
            out.setdefault((source, rc.rel(store), kind), []).append(
                {
                    "seed": seed,
                    "run": rc.rel(origin),
                    "strict": [table["success"]["successes"], table["success"]["n"]],
                    "gendp": [table["gendp_criterion"]["successes"], table["gendp_criterion"]["n"]],
                }
            )
    return out


def pooled(entries: list[dict[str, Any]], check: str) -> dict[str, Any]:
    from gendp_sim.evaluate import wilson_interval

    k = sum(e[check][0] for e in entries)
    n = sum(e[check][1] for e in entries)
    return {"n": n, "successes": k, "rate": k / n if n else 0.0, "ci95": wilson_interval(k, n)}


def within(a: dict[str, Any], b: dict[str, Any]) -> bool:
    """Does ``a``'s rate lie inside ``b``'s interval?"""
    return b["ci95"][0] <= a["rate"] <= b["ci95"][1]


def pool(runs: list[Path]) -> dict[str, Any]:
    rows = []
    for (source, store, kind), entries in sorted(trainings(runs).items()):
        entries.sort(key=lambda e: (e["seed"], e["run"]))
        rows.append(
            {
                "source": source, "store": store, "eval": kind, "trainings": entries,
                "strict": pooled(entries, "strict"), "gendp": pooled(entries, "gendp"),
            }
        )  # fmt: skip
    comparisons = []
    for kind in sorted({r["eval"] for r in rows}):
        for a in (r for r in rows if r["eval"] == kind and r["source"] == "rig"):
            for b in (r for r in rows if r["eval"] == kind and r["source"] == "sim"):
                comparisons.append(
                    {
                        "eval": kind, "rig_store": a["store"], "sim_store": b["store"],
                        **{
                            check: {
                                "rig_within_sim": within(a[check], b[check]),
                                "each_within_other": rc.overlap(a[check], b[check]),
                            }
                            for check in ("strict", "gendp")
                        },
                    }
                )  # fmt: skip
    return {"rows": rows, "comparisons": comparisons}


def report(result: dict[str, Any], runs: list[Path], out: Path) -> list[str]:
    def yes(v: bool) -> str:
        return "yes" if v else "no"

    lines = [
        "# Dress rehearsal, item 3 over several trainings",
        "",
        "Command: `.venv/bin/python scripts/rehearsal_pool.py "
        + " ".join(rc.rel(r) for r in runs)
        + f" --out {rc.rel(out)}`",
        "",
        "Each row pools the trainings of one store evaluated the same way (each training one "
        "`rehearsal_compare.py` run's evaluation, its `--train-seed` named); Wilson 95% "
        "intervals.",
    ]
    lines += rc.section(
        "Pooled",
        ["source", "store", "evaluated by", "trainings: strict (training seed)",
         "pooled strict", "pooled GenDP's criterion"],
        [[r["source"], f"`{r['store']}`", r["eval"],
          ", ".join(f"{e['strict'][0]}/{e['strict'][1]} ({e['seed']})" for e in r["trainings"]),
          rc.pct(r["strict"]), rc.pct(r["gendp"])]
         for r in result["rows"]],
    )  # fmt: skip
    lines += rc.section(
        "Item 3: the rig's pooled figure within the sim's interval",
        ["evaluated by", "rig store", "sim store", "strict: rig within sim / each within other",
         "GenDP's criterion: rig within sim / each within other"],
        [[c["eval"], f"`{c['rig_store']}`", f"`{c['sim_store']}`",
          f"{yes(c['strict']['rig_within_sim'])} / {yes(c['strict']['each_within_other'])}",
          f"{yes(c['gendp']['rig_within_sim'])} / {yes(c['gendp']['each_within_other'])}"]
         for c in result["comparisons"]],
    )  # fmt: skip
    return lines


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", type=Path, nargs="+", help="rehearsal_compare.py --out folders")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    runs = [r.resolve() for r in args.runs]
    missing = [str(r) for r in runs if not r.is_dir()]
    if missing:
        raise SystemExit(f"no such run folder: {', '.join(missing)}")
    result = pool(runs)
    if not result["rows"]:
        raise SystemExit("no evaluation (eval-SOURCE-EVAL/success.json) in those folders")
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    (out / "pooled.json").write_text(json.dumps(result, indent=2))
    (out / "POOLED.md").write_text("\n".join(report(result, runs, out)) + "\n")
    print(out / "POOLED.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
