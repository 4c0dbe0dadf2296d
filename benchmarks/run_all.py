"""Run every benchmark and write benchmarks/results/RESULTS.md (quoted by the README)."""

from __future__ import annotations

from benchmarks import bench_dubins, bench_encode_once, bench_hj_overhead, bench_latency, bench_world_model
from benchmarks.common import RESULTS
from sb3_hjsafe.common.utils import write_text_atomic


def main() -> None:
    dubins = bench_dubins.main()
    overhead = bench_hj_overhead.main()
    encode_once = bench_encode_once.main()
    latency = bench_latency.main()
    world_model = bench_world_model.main()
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
    lines += [
        "",
        "| frozen backbone, HJDQN batch 64 | naive: encode every batch (ms/step) | cached latents (ms/step) | speed-up "
        "| replay bytes/transition, naive | cached |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for name, row in encode_once.items():
        if "skipped" in row:
            lines.append(f"| {name} | skipped: {row['skipped']} | | | | |")
            continue
        ms, size = row["ms_per_gradient_step"], row["replay_bytes_per_transition"]
        lines.append(
            f"| {name} @ {row['backbone_image_size']} px | {ms['naive']:.1f} | {ms['cached']:.2f} "
            f"| {row['speedup_cached_over_naive']:.0f}x | {size['naive']['total']:,.0f} "
            f"| {size['cached']['total']:,.0f} ({row['latent_dtype']}) |"
        )
    lines += ["", *bench_latency.table(latency), "", *bench_world_model.table(world_model)]
    write_text_atomic(RESULTS / "RESULTS.md", "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
