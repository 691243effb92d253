"""The decoder campaign: every wire decoder on 100,000 mutated valid messages (transport.fuzzing),
against the marks a node relies on: no exception but DecodeError, no decoded message that
breaks its contract, no decode over 100 ms, and the process's peak memory under 100 MB above
where it started. Figures into experiments/results/decoder_campaign.

    python -m fleetmap.experiments.studies.decoder_campaign [--inputs 100000] [--seed 1]
"""

from __future__ import annotations

import argparse
import csv
import json
import resource
import time
from dataclasses import asdict
from pathlib import Path

from fleetmap.transport.fuzzing import campaign

RESULTS = Path(__file__).resolve().parent.parent / "results" / "decoder_campaign"
MAX_DECODE_MS = 100.0
MAX_MEMORY_MB = 100.0


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--inputs", type=int, default=100_000, help="inputs per decoder")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--out", type=Path, default=RESULTS)
    args = p.parse_args(argv)
    rss_before = _peak_rss_mb()
    t0 = time.perf_counter()
    figures = campaign(args.inputs, args.seed)
    wall_s = time.perf_counter() - t0
    memory_mb = _peak_rss_mb() - rss_before
    args.out.mkdir(parents=True, exist_ok=True)
    with open(args.out / "figures.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(
            [
                "decoder",
                "inputs",
                "decoded",
                "refused",
                "other_exceptions",
                "contract_broken",
                "max_decode_ms",
            ]
        )
        for name, fig in figures.items():
            w.writerow(
                [
                    name,
                    fig.inputs,
                    fig.decoded,
                    fig.refused,
                    fig.other_exceptions,
                    fig.contract_broken,
                    round(fig.max_decode_ms, 2),
                ]
            )
    worst_ms = max(f.max_decode_ms for f in figures.values())
    summary = {
        "inputs_per_decoder": args.inputs,
        "seed": args.seed,
        "decoders": len(figures),
        "other_exceptions": sum(f.other_exceptions for f in figures.values()),
        "contract_broken": sum(f.contract_broken for f in figures.values()),
        "max_decode_ms": round(worst_ms, 2),
        "peak_memory_growth_mb": round(memory_mb, 1),
        "wall_s": round(wall_s, 1),
        "examples": {n: asdict(f)["examples"] for n, f in figures.items() if f.examples},
    }
    summary["passes"] = (
        summary["other_exceptions"] == 0
        and summary["contract_broken"] == 0
        and worst_ms <= MAX_DECODE_MS
        and memory_mb <= MAX_MEMORY_MB
    )
    (args.out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    print(json.dumps(summary, indent=1))
    return 0 if summary["passes"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
