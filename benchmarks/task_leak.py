"""The task-leak decomposition: each source's share of the flange error the planner adds.

Runs every scenario under every variant of :data:`lac_casadi.experiments.leak.VARIANTS`
(the controller's decoupling terms, the projector, the simulated joint damping and
armature, torque clipping, the time step, a slower plan) in the modes none, horizon and
rti, with the compiled loop and the generated solvers, and writes a markdown table (with
the command line that produced it) and the rows as JSON.

    python benchmarks/task_leak.py [--scenarios collision,squeeze,passing,near_reach,f4_decisive,reach]
        [--variants "baseline,bias compensation"] [--modes none,horizon,rti] [--out docs/results/leak.md]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import sys
import time
from pathlib import Path

from lac_casadi.experiments.leak import LEAK_MODES, VARIANTS, format_leak_table, leak_rows, pick_variants, rows_as_dicts

DEFAULT_SCENARIOS = "collision,squeeze,passing,near_reach,f4_decisive,reach"


def _split(text: str) -> list[str]:
    return [s.strip() for s in text.split(",") if s.strip()]


def _header(command: str, wall_s: float) -> str:
    variants = "\n".join(f"- **{v.name}**: {v.what}" for v in VARIANTS)
    return f"""# Task leak: what the nullspace motion costs the flanges

Flange error max over both arms, per scenario, variant and mode. The *leak* of a variant is
e(horizon) - e(none) with its own `none` run; *leak removed* is the part of the baseline's
leak that the variant removes, (leak(baseline) - leak(variant)) / leak(baseline): +100 %
removes all of it, 0 % nothing, negative makes it worse. The *mu* columns are the smallest
manipulability of either arm over the run. Every run uses the compiled loop and the generated
solvers (`lac_casadi.experiments.leak`).

Variants:
{variants}

Produced by (`{platform.processor() or platform.machine()}`, {os.cpu_count()} CPUs, Python
{platform.python_version()}, {wall_s:.0f} s):

```bash
{command}
```

"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenarios", default=DEFAULT_SCENARIOS, help="comma-separated scenario names or TOML paths")
    parser.add_argument("--variants", default=None, help="comma-separated variant names (default: all)")
    parser.add_argument("--modes", default=",".join(LEAK_MODES))
    parser.add_argument("--generated-dir", default=None, help="generated-solver cache (default: generated/)")
    parser.add_argument("--out", default="docs/results/leak.md", help="the markdown file; the JSON goes beside it")
    args = parser.parse_args()

    variants = pick_variants(_split(args.variants) if args.variants else None)
    rows = []
    t0 = time.perf_counter()
    for scenario in _split(args.scenarios):
        rows += leak_rows(scenario, variants, _split(args.modes), generated_dir=args.generated_dir)
    wall = time.perf_counter() - t0
    command = "python " + " ".join(shlex.quote(a) for a in [sys.argv[0], *sys.argv[1:]])
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(_header(command, wall) + format_leak_table(rows) + "\n", encoding="utf-8")
    out.with_suffix(".json").write_text(json.dumps({"command": command, "rows": rows_as_dicts(rows)}, indent=1))
    print(format_leak_table(rows))
    print(f"wrote {out} and {out.with_suffix('.json')} ({wall:.0f} s)")


if __name__ == "__main__":
    main()
