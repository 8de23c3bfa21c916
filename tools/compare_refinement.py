"""The deployed odometry with the default refinement and guard and with changed settings, on the same sequences.

    .venv/bin/python tools/compare_refinement.py MODEL_DIR SEQ_DIR... [--set FIELD=VALUE ...] [--guard FIELD=VALUE ...]

Prints t_rel, r_rel and the guard's replacements of "snowlo (runtime)" with the defaults and with
``Refinement(FIELD=VALUE, ...)`` (``--set``) and ``MotionLimits`` fields (``--guard``), one line per simulated
sequence with ground truth (``--platform``: what carries the sensor); ``--finest-level`` / ``--points`` set the
changed row's network; ``--peers`` adds KISS-ICP and the network alone; ``--time N`` also times both on the first N
scans, interleaved in one process. How the refinement's settings were chosen on development seeds (docs/paper-silent.md).
"""

from __future__ import annotations

import argparse
import ast
import statistics
import time
from pathlib import Path

from snowlo.evaluation import methods
from snowlo.runtime.motion_guard import MotionLimits
from snowlo.runtime.options import DeploymentOptions
from snowlo.runtime.refine import Refinement


def setting_parser(option: str, settings: type):
    """argparse type for ``option FIELD=VALUE``: a field of the dataclass ``settings`` and a Python literal."""

    def parse(text: str) -> tuple[str, object]:
        field, _, value = text.partition("=")
        if field not in settings.__dataclass_fields__:
            raise argparse.ArgumentTypeError(f"{option} {text}: {settings.__name__} has no field {field!r}")
        try:
            return field, ast.literal_eval(value)
        except (ValueError, SyntaxError):
            return field, value  # a string, e.g. starts=prior

    return parse


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("model_dir", type=Path)
    parser.add_argument("sequences", type=Path, nargs="+")
    parser.add_argument("--set", dest="settings", action="append", default=[], type=setting_parser("--set", Refinement), metavar="FIELD=VALUE")
    parser.add_argument("--guard", action="append", default=[], type=setting_parser("--guard", MotionLimits), metavar="FIELD=VALUE")
    parser.add_argument("--finest-level", type=int, default=None, choices=range(4), help="the changed row's finest network level (default: the deployment's)")
    parser.add_argument("--points", type=int, default=None, help="the changed row's network at this N0 (default: the deployment's)")
    parser.add_argument("--threads", type=int, default=None, help="graph and kernel threads per run (1: two runs side by side on two cores)")
    parser.add_argument("--platform", default="car", help="what carries the sensor in every sequence (platforms.py): car, robot, handheld")
    parser.add_argument("--time", type=int, default=0, metavar="N", help="also time both on the first N scans, interleaved")
    parser.add_argument("--peers", action="store_true", help="also KISS-ICP and the network alone from the prior (as deployed) on each sequence")
    args = parser.parse_args()
    changed = Refinement(**dict(args.settings))
    network = {"finest_level": args.finest_level, "points_l0": args.points}
    rows = {"default": DeploymentOptions(), "changed": DeploymentOptions(refinement=changed, guard_settings=tuple(args.guard), **network)}
    print(f"changed: {changed}" + (f", guard {dict(args.guard)}" if args.guard else "") + "".join(f", {k} {v}" for k, v in network.items() if v is not None))
    for seq in args.sequences:
        cells = []
        for label, variant in rows.items():
            methods.SNOWLO_VARIANTS[label] = variant  # compare_methods looks a snowlo row up by name
            r = methods.compare_methods(args.model_dir, seq, args.threads, methods=(label,), platform=args.platform)[1][label]
            cells.append(f"{label} {r.t_rel:6.2f} % / {r.r_rel:6.2f} deg/100 m, ATE {r.ate:.3f} m, guard {r.replaced:3d} (kept by fit {r.overruled})")
        if args.peers:
            peers = ("KISS-ICP", "network only, from the prior")
            for name, r in methods.compare_methods(args.model_dir, seq, args.threads, methods=peers, platform=args.platform)[1].items():
                cells.append(f"{name} {r.t_rel:6.2f} % / {r.r_rel:6.2f} deg/100 m, ATE {r.ate:.3f} m")
        print(f"{seq.name:40s} " + " | ".join(cells), flush=True)
        if args.time:
            print(" " * 41 + interleaved_timing(args.model_dir, seq, rows, args.time), flush=True)


def interleaved_timing(model_dir: Path, seq_dir: Path, variants: dict[str, DeploymentOptions], frames: int) -> str:
    from snowlo.runtime.sources import open_sequence

    seq = open_sequence(seq_dir)
    runs = {label: v.odometry(model_dir, seq.frame_rate_hz) for label, v in variants.items()}
    refine_ms, register_ms = {label: [] for label in runs}, {label: [] for label in runs}
    for i in range(min(frames, len(seq))):
        scan = seq.read(i)
        for label, odometry in runs.items():
            t0 = time.perf_counter()
            odometry.register(scan)
            if i:  # the first scan has no pair
                register_ms[label].append((time.perf_counter() - t0) * 1e3)
                refine_ms[label].append(odometry.timings_ms["refine"])
    return " | ".join(
        f"{label} refine {statistics.median(refine_ms[label]):5.1f} ms, register {statistics.median(register_ms[label]):5.1f} ms" for label in runs
    )


if __name__ == "__main__":
    main()
