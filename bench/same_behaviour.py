"""Do two versions behave the same? Saves the simulate metrics of fixed runs, with the
wall-clock figures dropped, and compares them with a saved set.

The runs: the shipped thesis-sim1, thesis-sim2 and warehouse-demo; thesis-sim2 with
noise (seed 1); generated 20-robot (all tasks at once) and 50-robot (posted over ten
minutes, cross aisles) warehouses. A refactor that changes no behaviour leaves every
file identical.

    python bench/same_behaviour.py save DIR       # on the old version
    python bench/same_behaviour.py compare DIR    # on the new one: exit 1 on a change
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path
from typing import Any

sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).parent]
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import scenarios  # noqa: E402
from app.simulation import Simulation  # noqa: E402
from sim import Noise, generate_scenario, load_scenario  # noqa: E402

WALL_CLOCK = {
    "wall_time_s",
    "real_time_factor",
    "time_share",
    "controller",
    "compute_s",
}
RUNS = ("thesis-sim1", "thesis-sim2", "warehouse-demo", "noise1", "gen20", "gen50")


def _strip(m: Any) -> Any:
    if isinstance(m, dict):
        return {k: _strip(v) for k, v in m.items() if k not in WALL_CLOCK}
    if isinstance(m, list):
        return [_strip(v) for v in m]
    return m


def metrics(name: str) -> dict[str, Any]:
    """The metrics of run ``name`` without its wall-clock figures."""
    if name == "gen50":
        sc = generate_scenario(
            50,
            200,
            0.1,
            seed=0,
            release_span_s=600,
            cross_aisle_m=3.5,
            team_spacing_m=5.0,
        )
        m = Simulation(sc, seed=0).run(7200).metrics
    elif name == "gen20":
        m = (
            Simulation(generate_scenario(20, 60, 0.15, seed=3), seed=0)
            .run(3600)
            .metrics
        )
    elif name == "noise1":
        sc = load_scenario(scenarios.path("thesis-sim2"))
        m = Simulation(sc, seed=1, noise=Noise(0.01, 0.05)).run(600).metrics
    else:
        m = Simulation(load_scenario(scenarios.path(name)), seed=0).run(3600).metrics
    return dict(_strip(m))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("action", choices=["save", "compare"])
    ap.add_argument("dir", type=Path)
    ap.add_argument("--runs", nargs="*", default=list(RUNS), choices=RUNS)
    args = ap.parse_args()
    out = args.dir if args.action == "save" else Path(tempfile.mkdtemp())
    out.mkdir(parents=True, exist_ok=True)
    changed = 0
    for name in args.runs:
        text = json.dumps(metrics(name), indent=1, sort_keys=True)
        (out / f"{name}.json").write_text(text)
        if args.action == "save":
            print(f"{name}: saved")
            continue
        saved = json.loads((args.dir / f"{name}.json").read_text())
        new = json.loads(text)
        # keys the old version did not print are additions, not changes
        added = sorted(set(new) - set(saved))
        same = saved == {k: v for k, v in new.items() if k in saved}
        changed += not same
        extra = f" (new keys: {', '.join(added)})" if added else ""
        print(f"{name}: {'same' if same else 'CHANGED'}{extra}")
    return 1 if changed else 0


if __name__ == "__main__":
    raise SystemExit(main())
