"""Is the zoo agent a benchmark that can rank pruners? SR on held-out episodes when the agent sees
everything, nothing (black frames), a random 10 % of the tokens, or an oracle's 10 % (the patches that
change most when the goal object is removed from the scene, rendered both ways, then, where the goal
covers fewer patches than the budget, the random pruner's own choice: random plus the goal).

    python tools/zoo_sanity.py zoo/streamvln_zoo_miniworld --style goal --episodes 100
    python tools/zoo_sanity.py zoo/streamvln_zoo_miniworld --modes full,oracle --episodes 30 --actions

The library behind it (what it computes, reads and writes): `zoo.sanity`.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from eval.analysis.markdown import markdown_table
from zoo.sanity import MODES, sanity


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoint")
    ap.add_argument("--style", default="goal", choices=["goal", "r2r", "rxr"])
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--ratio", type=float, default=0.9)
    ap.add_argument("--success-distance", type=float, default=1.0)
    ap.add_argument("--max-steps", type=int, default=200, help="per episode (an agent that never stops costs 500)")
    ap.add_argument("--modes", default=",".join(MODES), help="comma-separated subset of " + ", ".join(MODES))
    ap.add_argument("--workers", type=int, default=1, help="processes (one torch thread each)")
    ap.add_argument("--actions", action="store_true", help="also tabulate agent vs teacher actions per step")
    ap.add_argument("--camera-height", type=float, default=None, help="m (default: the env's)")
    ap.add_argument("--hfov", type=float, default=None, help="degrees (default: the env's)")
    ap.add_argument("--out", default=None, help="write the results as JSON here")
    args = ap.parse_args()
    if args.episodes < 1:
        raise SystemExit(f"--episodes must be >= 1, got {args.episodes}")
    modes = tuple(m for m in args.modes.split(",") if m)
    res = sanity(
        args.checkpoint,
        args.style,
        args.episodes,
        args.ratio,
        args.success_distance,
        args.max_steps,
        modes=modes,
        workers=args.workers,
        actions=args.actions,
        camera={k: v for k, v in (("camera_height", args.camera_height), ("hfov", args.hfov)) if v is not None},
    )
    print(
        f"{args.episodes} val_unseen {args.style} episodes, greedy decoding, success within {args.success_distance:g} m"
    )
    rows = [
        [mode, f"{m['success']:.1f} ± {m['stderr'].get('success', float('nan')):.1f}", f"{m['spl']:.1f}"]
        + [f"{m['oracle_success']:.1f}", f"{m['navigation_error']:.2f}", f"{m['ndtw']:.1f}", f"{m['steps_taken']:.1f}"]
        for mode, m in res.items()
    ]
    print("\n".join(markdown_table(["mode", "SR (± s.e.)", "SPL", "OS", "NE (m)", "nDTW", "steps"], rows)))
    if "gap_vs_random" in res.get("oracle", {}):
        gap, se = res["oracle"]["gap_vs_random"], res["oracle"]["gap_stderr"]
        verdict = "passes" if gap >= 10 else "fails"
        print(f"oracle - random: {gap:+.1f} ± {se:.1f} SR points (paired s.e.; {verdict} the >= 10 check)")
    if args.actions:
        print(
            "agent vs teacher per step, by patches the goal covers; rows teacher, columns agent (stop fwd left right)"
        )
        for mode, m in res.items():
            for bucket, t in m["actions"].items():
                print(f"  {mode} goal {bucket}: {t['steps']} steps, agree {t['agreement']:.2f}, {t['confusion']}")
    if args.out:
        Path(args.out).write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
