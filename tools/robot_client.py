"""Reference robot client for tools/serve.py: streams frames, executes the returned actions on the
caller's (motor) thread while an inference thread has the next request in flight, and prints the
latency of every request.

    python tools/serve.py &                                                     # the server: prints a token
    export STPRUNE_TOKEN=...                                                    # that token (or --token)
    python tools/robot_client.py --env miniworld --episode 3                    # an embedded-env episode
    python tools/robot_client.py --frames recorded/ --instruction "Walk to the door and stop."

The library behind it (what it computes, reads and writes): `eval.serving.client`.
"""

from __future__ import annotations

import argparse
import os

from eval.serving.client import EnvRobot, FolderRobot, drive


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--url", default="http://127.0.0.1:8000")
    p.add_argument(
        "--token", default=os.environ.get("STPRUNE_TOKEN"), help="the server's token (default: $STPRUNE_TOKEN)"
    )
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--frames", help="folder of PNG / JPEG frames, streamed in name order")
    src.add_argument("--env", choices=["miniworld"], help="embedded environment (its episode gives the instruction)")
    p.add_argument("--split", default="val_unseen", help="miniworld split: train | val_seen | val_unseen")
    p.add_argument("--episode", type=int, default=0, help="episode index in the split")
    p.add_argument("--image-size", type=int, default=224, help="env frame size")
    p.add_argument("--max-steps", type=int, default=500, help="env step limit")
    p.add_argument("--instruction", help="the instruction (required with --frames)")
    p.add_argument("--mode", choices=["chunk", "step"], help="session mode (default: the server's)")
    p.add_argument("--prefetch", type=int, default=1, help="actions left in a chunk when the next request starts")
    p.add_argument("--action-s", type=float, default=0.1, help="seconds the motor thread takes per action")
    p.add_argument("--format", choices=["png", "jpeg"], default="png")
    p.add_argument("--max-requests", type=int, default=1000)
    args = p.parse_args(argv)
    if not args.token:
        p.error("--token or STPRUNE_TOKEN is needed: the token tools/serve.py printed when it started")
    if args.frames:
        if not args.instruction:
            p.error("--frames needs --instruction")
        robot, instruction = FolderRobot(args.frames), args.instruction
    else:
        from eval.envs import build_env
        from eval.envs.miniworld import load_miniworld

        episodes = load_miniworld(args.split, args.episode + 1, "r2r")
        env = build_env("miniworld", max_steps=args.max_steps, image_size=args.image_size)
        robot = EnvRobot(env, episodes[args.episode])
        instruction = args.instruction or robot.episode.instruction
    print(f"instruction: {instruction}")
    drive(args.url, instruction, robot, args.mode, args.prefetch, args.action_s, args.format, args.max_requests,
          token=args.token)  # fmt: skip
    if isinstance(robot, EnvRobot):
        m = robot.metrics()
        print(f"success {m['success']:.0f}  distance to goal {m['navigation_error']:.2f} m  steps {m['steps_taken']}")


if __name__ == "__main__":
    main()
