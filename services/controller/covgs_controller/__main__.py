"""``covgs controller``: the UVS controller service (``--oracle-service`` runs the oracle instead)."""

from __future__ import annotations

import argparse
import logging
import sys
import threading

from covgs_shared.bus import SessionArgs, add_session_args
from covgs_shared.procs import StopSignal

from covgs_controller.scaling import (
    DEFAULT_BEST_WEIGHTS,
    format_forms,
    parse_scales,
    parse_weights,
)
from covgs_controller.service import ERROR_SOURCES, ControllerOptions, ControllerService
from covgs_controller.uvs import PROBE_ORDERS, UVSConfig


def _joints(text: str) -> list[int] | None:
    if text.strip() in ("", "all"):
        return None
    return [int(p) for p in text.split(",") if p.strip()]


def build_parser(prog: str) -> argparse.ArgumentParser:
    d = UVSConfig()
    p = argparse.ArgumentParser(prog=prog, description="Uncalibrated visual servoing controller.",
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--oracle-service", action="store_true",
                   help="run the oracle error source instead (its flags: --task, --cameras, --noise-px)")
    p.add_argument("--errors", choices=sorted(ERROR_SOURCES), default="perception",
                   help="error source: learned perception or the sim-truth oracle")
    p.add_argument("--gain", type=float, default=d.gain, help="lambda in q_dot = -lambda J^+ E (1/s)")
    p.add_argument("--tolerance", type=float, default=d.tolerance,
                   help="converged when |E_normalised| < this")
    p.add_argument("--converge-frames", type=int, default=d.converge_frames,
                   help="frames in a row under tolerance before CONVERGED")
    p.add_argument("--deadline", type=float, default=0.3, help="HOLD when no fresh error for this long (s)")
    p.add_argument("--ttl", type=float, default=0.25, help="time-to-live of every command (s)")
    p.add_argument("--joints", type=_joints, default=None,
                   help="controlled joint indices, e.g. 0,1,2 (default all)")
    p.add_argument("--probe-delta", type=float, default=d.probe_delta, help="exploratory joint motion (rad)")
    p.add_argument("--reprobe-delta", type=float, default=d.reprobe_delta,
                   help="exploratory joint motion of a re-probe (rad; 0: --probe-delta)")
    p.add_argument("--broyden-alpha", type=float, default=d.broyden_alpha, help="Broyden step size in (0, 1]")
    p.add_argument("--rls-forget", type=float, default=d.rls_forget,
                   help="update J by recursive least squares with this forgetting factor in "
                        "(0, 1] instead of Broyden's rank-1 update (0: Broyden)")
    p.add_argument("--rls-prior", type=float, default=d.rls_prior,
                   help="with --rls-forget: the probed J's weight, as the squared length "
                        "(rad^2) of one secant it is worth")
    p.add_argument("--cond-max", type=float, default=d.cond_max,
                   help="roll back Jacobian updates above this condition number")
    p.add_argument("--max-step", type=float, default=d.max_step,
                   help="max joint step per control period (rad)")
    p.add_argument("--max-velocity", type=float, default=d.max_velocity,
                   help="joint speed limit (rad/s) when the robot's description gives none")
    p.add_argument("--null-gain", type=float, default=d.null_gain,
                   help="joint-limit avoidance gain in the null space")
    p.add_argument("--max-explorations", type=int, default=d.max_explorations,
                   help="explorations an episode may start (the first and its re-probes); "
                        "then FAULT, or with --budget the return to the best iterate")
    p.add_argument("--probe-order", choices=PROBE_ORDERS, default=d.probe_order,
                   help="sweep: the 2n probe points in one pass, J their least-squares fit; "
                        "joint: joint by joint, q0 -> +d -> -d -> q0")
    p.add_argument("--probe-frames", type=int, default=d.probe_frames,
                   help="frames held at each probe point; their median is its error")
    p.add_argument("--gate-frames", type=int, default=d.gate_frames,
                   help="an error component off J's prediction is replaced by it for up to this "
                        "many frames in a row (0: no gate)")
    p.add_argument("--gate-abs", type=float, default=d.gate_abs,
                   help="the gate: off by more than this (normalised) ...")
    p.add_argument("--gate-rel", type=float, default=d.gate_rel,
                   help="... plus this times the predicted change")
    p.add_argument("--secant-skips-jumps", action=argparse.BooleanOptionalAction,
                   default=d.secant_skips_jumps,
                   help="a jump of the error believed after --gate-frames (a new selection) "
                        "makes no Broyden secant in its rows")
    p.add_argument("--trust-ref", type=float, default=d.trust_ref,
                   help="per-component trust: gain factor 1 / (1 + (s / REF)^2), s the RMS of the "
                        "component's recent innovations (normalised units; 0: off)")
    p.add_argument("--backtrack", type=float, default=d.backtrack,
                   help="a re-probe where |E| is over this times the episode's least first moves "
                        "back to where that was (0: off)")
    p.add_argument("--settle-share", type=float, default=d.settle_share,
                   help="a backtrack that finds |E| still high back where it was least stays "
                        "there (SETTLED) once the least was under this times the first |E| "
                        "(0: off)")
    p.add_argument("--quiet-share", type=float, default=d.quiet_share,
                   help="no re-probe for a stall or a growth while |E| is under this times the "
                        "episode's first |E| (0: off)")
    p.add_argument("--quiet-stop", action=argparse.BooleanOptionalAction, default=d.quiet_stop,
                   help="with --quiet-share: a stall under that share settles (SETTLED, held "
                        "until the next episode) instead of servoing on")
    p.add_argument("--budget", type=float, default=d.budget,
                   help="episode budget (s of observation stamps): once spent, go back to the "
                        "joints where the median |w * E| (--best-weights) over --best-window "
                        "servo frames was least and settle there (SETTLED; 0: off)")
    p.add_argument("--best-window", type=int, default=d.best_window,
                   help="consecutive servo frames whose median |w * E| --budget minimises")
    p.add_argument("--best-weights", type=parse_weights,
                   default=format_forms(DEFAULT_BEST_WEIGHTS),
                   help="per-form weights of the error's components in --budget's merit (a "
                        "form not named counts 1); parallel=0: the return goes back to where "
                        "the other forms' error was least; parallel=1: to where |E| was")
    p.add_argument("--progress-merit", action=argparse.BooleanOptionalAction,
                   default=d.progress_merit,
                   help="the re-probe tests (stall, growth, the backtrack) read the merit of "
                        "--best-weights instead of |E|")
    p.add_argument("--deadband-k", type=float, default=d.deadband_k,
                   help="each error component is shrunk towards zero by this many robust standard "
                        "deviations of its recent innovations, for the law, the progress tests "
                        "and convergence (0: off)")
    p.add_argument("--period", type=float, default=d.period, help="control period assumed until measured (s)")
    p.add_argument("--scale", type=parse_scales, default={},
                   help="per-form error divisors, e.g. point_to_point=560,parallel=1 "
                        "(default: focal length for pixels, 1 for sines)")
    p.add_argument("--focal", type=float, default=500.0,
                   help="focal length (px) for cameras the description lacks")
    p.add_argument("--describe-timeout", type=float, default=3.0,
                   help="how long to wait for the robot description (s)")
    p.add_argument("--instance", default=None, help="instance id in the liveliness token (default random)")
    p.add_argument("-v", "--verbose", action="store_true")
    add_session_args(p)
    return p


def build_options(ns: argparse.Namespace) -> ControllerOptions:
    """The service's options from the parsed flags; ValueError names a bad field."""
    cfg = UVSConfig(gain=ns.gain, tolerance=ns.tolerance, converge_frames=ns.converge_frames,
                    probe_delta=ns.probe_delta, reprobe_delta=ns.reprobe_delta,
                    broyden_alpha=ns.broyden_alpha, rls_forget=ns.rls_forget,
                    rls_prior=ns.rls_prior,
                    cond_max=ns.cond_max, max_step=ns.max_step, max_velocity=ns.max_velocity,
                    null_gain=ns.null_gain, period=ns.period, probe_frames=ns.probe_frames,
                    probe_order=ns.probe_order,
                    max_explorations=ns.max_explorations,
                    gate_frames=ns.gate_frames, gate_abs=ns.gate_abs, gate_rel=ns.gate_rel,
                    backtrack=ns.backtrack, trust_ref=ns.trust_ref,
                    secant_skips_jumps=ns.secant_skips_jumps, settle_share=ns.settle_share,
                    quiet_share=ns.quiet_share, quiet_stop=ns.quiet_stop,
                    deadband_k=ns.deadband_k, budget=ns.budget,
                    best_window=ns.best_window, progress_merit=ns.progress_merit)
    return ControllerOptions(errors=ns.errors, uvs=cfg, deadline=ns.deadline, ttl=ns.ttl,
                             joints=ns.joints, scales=ns.scale, best_weights=ns.best_weights,
                             default_focal=ns.focal, describe_timeout=ns.describe_timeout)


def main(argv: list[str] | None = None, prog: str = "covgs controller") -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--oracle-service" in argv:
        from covgs_controller import oracle

        return oracle.main([a for a in argv if a != "--oracle-service"], prog=f"{prog} --oracle-service")
    ns = build_parser(prog).parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if ns.verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        opts = build_options(ns)
    except ValueError as exc:  # the field's flag is its name with dashes
        name = str(exc).split()[0]
        print(f"{prog}: --{name.replace('_', '-')}{str(exc)[len(name):]}", file=sys.stderr)
        return 2
    svc = ControllerService(SessionArgs.from_namespace(ns), opts, instance=ns.instance)
    stop = threading.Event()
    StopSignal(stop.set)
    svc.start()
    try:
        while not stop.wait(0.2):
            pass
    finally:
        # threads first, then the session they publish on
        svc.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
