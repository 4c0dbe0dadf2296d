"""Run every benchmark and write benchmarks/results/RESULTS.md (quoted by the README)."""

from __future__ import annotations

from benchmarks import bench_dubins, bench_hj_overhead
from benchmarks.common import RESULTS
from sb3_hjsafe.common.utils import write_text_atomic


def main() -> None:
    dubins = bench_dubins.main()
    overhead = bench_hj_overhead.main()
    lines = ["| Dubins env (1 core) | steps/s (median of 3 rounds) |", "|---|---:|"]
    lines += [f"| {size} | {row['steps_per_second']:,.0f} |" for size, row in dubins.items()]
    lines += [
        "",
        "| gradient step, CnnPolicy 64 px, batch 64 | SB3 parent (ms) | HJ (ms) | HJ / parent |",
        "|---|---:|---:|---:|",
    ]
    for name, row in overhead.items():
        parent, child = row["ms_per_gradient_step"].values()
        lines.append(f"| {name.upper()} vs HJ{name.upper()} | {parent:.1f} | {child:.1f} | {row['ratio_hj_over_sb3']:.2f} |")
    write_text_atomic(RESULTS / "RESULTS.md", "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
