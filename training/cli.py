"""``guidewalk-train``: teacher training (and, as they land, distillation, fine-tuning, evaluation, export)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from training.eval_teacher import ROBOTS
from training.nav_env import LEVEL_SAMPLING
from training.physics_backend import PHYSICS, TRAINING_PHYSICS
from training.student import ABLATIONS
from training.student import PRESETS as STUDENT_PRESETS
from training.teacher import PRESETS


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="guidewalk-train", description=__doc__)
    sub = p.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("teacher", help="train the privileged locomotion teacher (PPO [+ AMP])")
    t.add_argument("--preset", choices=sorted(PRESETS), default="cpu")
    t.add_argument("--out", type=Path, default=None, help="run folder (default runs/teacher_<preset>)")
    t.add_argument("--iterations", type=int, default=None, help="train until this learning iteration")
    t.add_argument("--resume", action="store_true", help="continue from <out>/latest.pt")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--nthread", type=int, default=2, help="physics threads")
    _threads_options(t)
    t.add_argument("--no-amp", action="store_true", help="plain PPO with the gait priors only")
    _physics_option(t, TRAINING_PHYSICS, "MuJoCo in threads (mujoco.rollout), or MuJoCo Warp (the GPU if there is one)")
    e = sub.add_parser("eval-teacher", help="velocity tracking and fall rate per terrain")
    e.add_argument("--checkpoint", type=Path, required=True)
    e.add_argument("--preset", choices=sorted(PRESETS), default="cpu")
    e.add_argument("--episodes", type=int, default=100, help="episodes per terrain")
    e.add_argument("--level", type=int, default=2, help="terrain difficulty level")
    e.add_argument("--seed", type=int, default=123)
    e.add_argument("--out", type=Path, default=None, help="JSON path (default next to the checkpoint)")
    e.add_argument("--vx-max", type=float, default=None, help="commands up to this (default the full 1 m/s)")
    e.add_argument("--wz-max", type=float, default=None, help="turn commands up to this (default 1 rad/s)")
    e.add_argument("--robot", choices=ROBOTS, default="randomised",
                   help="training's domain-randomised variants, or the robot description as it is")
    s = sub.add_parser("student", help="Stage 1 (DAgger) + Stage 2 (PPO + BC) from a teacher checkpoint, then export")
    s.add_argument("--teacher", type=Path, required=True, help="locomotion-teacher checkpoint (latest.pt)")
    s.add_argument("--preset", choices=sorted(STUDENT_PRESETS), default="cpu")
    s.add_argument("--out", type=Path, default=None, help="run folder (default runs/student_<preset>[_<ablation>])")
    s.add_argument("--ablation", choices=ABLATIONS, default=None, help="the paper's ablations (section 4.1)")
    s.add_argument("--dagger-rounds", type=int, default=None, help="train Stage 1 until this many rounds")
    s.add_argument("--ppo-iterations", type=int, default=None, help="train Stage 2 until this iteration")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--nthread", type=int, default=2, help="physics threads")
    s.add_argument("--route", action="store_true",
                   help="aim DWA down a shortest path when a wall blocks the line to the goal (training.route)")
    s.add_argument("--levels", choices=LEVEL_SAMPLING, default="curriculum",
                   help="each episode's terrain level: the success curriculum, or a uniform draw over all levels")
    _threads_options(s)
    _physics_option(s, TRAINING_PHYSICS, "MuJoCo in threads (mujoco.rollout), or MuJoCo Warp (the GPU if there is one)")
    v = sub.add_parser("eval", help="NSR, T, PO, TSR, joint acceleration and smoothness of an exported student")
    who = v.add_mutually_exclusive_group(required=True)
    who.add_argument("--policy", type=Path, help="exported student (TorchScript)")
    who.add_argument("--teacher", type=Path, help="locomotion-teacher checkpoint: score the composite teacher")
    v.add_argument("--envs", type=int, default=64, help="robots per scene")
    v.add_argument("--seed", type=int, default=0)
    v.add_argument("--level", type=int, default=1,
                   help="terrain difficulty: a level of the training curriculum (0 = easiest)")
    v.add_argument("--name", default="ours", help="row name in the table")
    _physics_option(v, PHYSICS, "training's physics, the HIL emulator's explicit 1 kHz PD (sim-to-sim check; slow), "
                                "or training's on MuJoCo Warp", default="rollout")
    v.add_argument("--out", type=Path, default=None, help="output folder (default next to the policy)")
    tb = sub.add_parser("table", help="one Table 1 from several evaluations (ours, each ablation that was run)")
    tb.add_argument("--row", nargs=2, action="append", metavar=("NAME", "EVAL_JSON"), required=True,
                    help="a row: its name and a guidewalk-train eval's eval.json (repeat, in table order)")
    tb.add_argument("--out", type=Path, required=True, help="markdown file (a .json beside it)")
    d = sub.add_parser("ddp-check", help="N gloo ranks on loopback make the update one process makes on all their data")
    d.add_argument("--nproc", type=int, default=2, help="ranks to spawn")
    d.add_argument("--tolerance", type=float, default=1e-5, help="largest parameter difference from one process")
    args = p.parse_args(argv)
    if args.cmd in ("teacher", "student") and args.physics is None:
        args.physics = _preset_physics(args.cmd, args.preset)
    if getattr(args, "physics", None) == "warp":
        _require_warp(p)
    if args.cmd == "ddp-check":
        from training.ddp_check import report

        if args.nproc < 2:
            p.error("--nproc must be at least 2")
        return report(args.nproc, args.tolerance)
    if args.cmd == "teacher":
        from training.teacher import train_teacher

        out = args.out or Path(f"runs/teacher_{args.preset}")
        path = train_teacher(args.preset, out, args.iterations, args.resume, args.seed, args.nthread,
                             args.torch_threads, amp=not args.no_amp, physics=args.physics,
                             update_threads=args.update_threads)
        print(f"checkpoint: {path}")
    elif args.cmd == "eval-teacher":
        from training.eval_teacher import run

        if not args.checkpoint.is_file():
            p.error(f"no checkpoint at {args.checkpoint}")
        try:
            run(args.checkpoint, args.preset, args.episodes, args.level, args.seed, args.out, args.vx_max, args.wz_max,
                args.robot)
        except ValueError as e:
            p.error(str(e))
    elif args.cmd == "student":
        from training.student import StudentRun, train_student

        if not args.teacher.is_file():
            p.error(f"no teacher checkpoint at {args.teacher}")
        out = args.out or Path(f"runs/student_{args.preset}" + (f"_{args.ablation}" if args.ablation else ""))
        run = StudentRun(args.teacher, args.preset, out, args.ablation, args.seed, args.nthread, args.route,
                         args.levels, args.physics)
        path = train_student(run, args.dagger_rounds, args.ppo_iterations, args.torch_threads, args.update_threads)
        print(f"student: {path}")
    elif args.cmd == "eval":
        from policy.export import ContractError
        from training.evaluate import evaluate, table

        subject = args.teacher or args.policy
        if not subject.is_file():
            p.error(f"no such file: {subject}")
        try:
            result = evaluate(subject, args.envs, args.seed, args.level, args.out or subject.parent / "eval",
                              args.name, teacher=args.teacher is not None, physics=args.physics)
        except (ContractError, ValueError) as e:
            p.error(str(e))
        print(table([result]))
    elif args.cmd == "table":
        from training.evaluate import write_table

        try:
            print(write_table([(name, Path(path)) for name, path in args.row], args.out))
        except ValueError as e:
            p.error(str(e))
    return 0


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def _threads_options(parser: argparse.ArgumentParser) -> None:
    """Torch threads while collecting, and the most an update may use (as other processes leave free)."""
    parser.add_argument("--torch-threads", type=_positive_int, default=1, help="torch threads while collecting")
    parser.add_argument("--update-threads", type=_positive_int, default=None,
                        help="the most threads an update may use, as many as the load measured during the "
                             "collection leaves free (default: this process's CPUs; 1: one thread throughout)")


def _physics_option(parser: argparse.ArgumentParser, choices: tuple[str, ...], help: str,
                    default: str | None = None) -> None:
    """``--physics``; without a default the preset's backend is used (``paper``: warp, the others rollout)."""
    parser.add_argument("--physics", choices=choices, default=default, help=help)


def _preset_physics(cmd: str, preset: str) -> str:
    """The backend a preset trains on when ``--physics`` is not given (``paper``: warp; the others rollout)."""
    return (PRESETS if cmd == "teacher" else STUDENT_PRESETS)[preset].get("physics", "rollout")


def _require_warp(parser: argparse.ArgumentParser) -> None:
    """Stop with one line (not a traceback from deep in the env) when ``--physics warp`` cannot run here."""
    from training.physics_warp import WarpUnavailable, import_mujoco_warp

    try:
        import_mujoco_warp()
    except WarpUnavailable as e:
        parser.error(str(e))


if __name__ == "__main__":
    sys.exit(main())
