#!/usr/bin/env python3
"""Prints the campaign table of docs/results/reliability.md from fuzz/logs/ and fuzz/artifacts/.

    python3 fuzz/summary.py [BUDGETS]     BUDGETS: target:cpu_s,... (default: the ones in docs/results/reliability.md)

Per target: the CPU seconds spent (logs/TARGET.cpu_s), the executions (per run of the fuzzer, libFuzzer's final
`stat::number_of_executed_units`, or for a run killed before it printed them, the last `#N` it logged: a lower
bound), the corpus files, and the artifacts (crashes, hangs, over-allocations, slow units) with their kind.
"""

import re
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
DEFAULT = ("tfrecord:1800,frame:1800,nuscenes_table:1800,nuscenes_tables:1800,pcd:1200,map_expansion:1200,"
           "image:1200,range_image:1200,results:1200,checkpoint:1200,config:1200")


def executions(log: Path):
    total, exact = 0, True
    for run in re.split(r"^== .*: start.*$", log.read_text(errors="replace"), flags=re.M)[1:]:
        final = re.findall(r"stat::number_of_executed_units: (\d+)", run)
        if final:
            total += int(final[-1])
        else:
            counts = [int(n) for n in re.findall(r"^#(\d+)\s", run, flags=re.M)]
            total += max(counts, default=0)
            exact = exact and not counts
    return total, exact


def main():
    budgets = dict(j.split(":") for j in (sys.argv[1] if len(sys.argv) > 1 else DEFAULT).split(","))
    print("| target | CPU s (budget) | executions | corpus files | crashes, hangs, over-allocations |")
    print("| --- | --- | --- | --- | --- |")
    for target, budget in budgets.items():
        cpu = HERE / "logs" / f"{target}.cpu_s"
        spent = int(cpu.read_text()) if cpu.is_file() else 0
        log = HERE / "logs" / f"{target}.log"
        execs, exact = executions(log) if log.is_file() else (0, True)
        corpus = HERE / "corpus" / target
        files = sum(1 for p in corpus.iterdir() if p.is_file()) if corpus.is_dir() else 0
        arts = sorted(p.name for p in (HERE / "artifacts" / target).glob("*")) if (HERE / "artifacts" / target).is_dir() else []
        kinds = {}
        for a in arts:
            kind = a.split("-")[0] + ("-unit" if a.startswith("slow-unit") else "")
            kinds[kind] = kinds.get(kind, 0) + 1
        bugs = {k: v for k, v in kinds.items() if k != "slow-unit"}
        found = ", ".join(f"{v} {k}" for k, v in bugs.items()) or "none"
        if "slow-unit" in kinds:
            found += f" ({kinds['slow-unit']} slow-unit records)"
        execs_s = f"{execs:,}" if exact else f"≥ {execs:,}"
        print(f"| `{target}` | {spent} ({budget}) | {execs_s} | {files} | {found} |")


if __name__ == "__main__":
    main()
