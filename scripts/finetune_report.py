"""Summarise `lvs finetune` runs: test success before finetune, at the best evaluation and at the
end, with wall time and update speed. Usage: python scripts/finetune_report.py RUN [RUN ...]"""

import json
import sys
from pathlib import Path


def pct(x):
    return f"{100 * x:.1f}%"


def main(runs):
    print("| run | updates | before (short / long) | best (at update) | last (short / long) | last SPL | ms / update | test success at each evaluation |")
    print("|---|---|---|---|---|---|---|---|")
    for r in map(Path, runs):
        rows = [json.loads(l) for l in (r / "metrics.jsonl").read_text().splitlines() if l.strip()]
        ev = [x for x in rows if "eval_success_rate" in x]
        ms = [x["update_ms"] for x in rows if "update_ms" in x]
        if not ev:
            print(f"| {r.name} | – | no evaluations (run without --val) | | | | | |")
            continue
        a, z = ev[0], ev[-1]
        best = max(ev, key=lambda x: x["eval_success_rate"])
        f = lambda x: f"{pct(x['eval_success_rate'])} ({pct(x['eval_success_rate_short'])} / {pct(x['eval_success_rate_long'])})"
        med = sorted(ms)[len(ms) // 2] if ms else float("nan")
        print(f"| {r.name} | {z['updates']} | {f(a)} | {pct(best['eval_success_rate'])} ({best['updates']}) | {f(z)} | "
              f"{z['eval_spl']:.3f} | {med:.0f} | {' → '.join(f'{100 * x["eval_success_rate"]:.0f}' for x in ev)} |")


if __name__ == "__main__":
    main(sys.argv[1:])
