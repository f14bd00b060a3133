"""The command line of ``benchmarks/exo.py`` (and of the scripts that reuse it: ``exo_quick``, ``exo_attribution``,
``exo_hf_source``): the recipe's constants, the flags, and their checks (one line on stderr, exit status 2)."""

from __future__ import annotations

import sys

from _common import RESULTS_DIR, OneLineParser

BETA_RATE = 4e-5
RECIPE = {"task": "mixed", "patients": "0.3", "obs": "rates", "integral": "0.05:0.1", "exo": "on"}
REWARD = {"alpha": 1.0, "alpha_abs": 1.0}  # 1/rad², 1/rad; β stays the env's 1e-3 (1/(N·m)²)
WINDOW = {"reward_window_s": 0.0, "early_weight": 1.0}  # the learners' objective window (module docstring)
GAIN_LR_SCALE = 1.0  # pid_mlp's log-gains' step as a multiple of the residual's
RESIDUAL_INPUTS = "all"  # what pid_mlp's residual reads (elbow_jax.agents.hybrid.RESIDUAL_INPUTS)
LEARNERS = ("pid_mlp", "apg")
FAMILIES = ("steps", "reaches", "sinusoids", "recorded_style")
DESCRIPTION = ("Issue 20's benchmark: the learned controllers under the exoskeleton preset against the tuned and "
               "paper-tuned laws.")  # exo.py's first docstring line


def parse_args(argv):
    p = OneLineParser(prog="exo.py", description=DESCRIPTION)
    p.add_argument("--learners", default=",".join(LEARNERS), help="comma-separated learners (first: the candidate)")
    p.add_argument("--seeds", type=int, default=5, help="training seeds of the candidate (the first learner)")
    p.add_argument("--other-seeds", type=int, default=2, help="training seeds of the other learners")
    p.add_argument("--patients", type=int, default=1000, help="episodes per family of the suite")
    p.add_argument("--spread", type=float, default=0.2, help="--exo-spread of training and suite")
    p.add_argument("--iterations", type=int, default=1000, help="iterations of each learner")
    p.add_argument("--tuned-iters", type=int, default=200, help="iterations of each tuned law")
    p.add_argument("--beta-rate", type=float, default=BETA_RATE)
    p.add_argument("--reward-window-s", type=float, default=WINDOW["reward_window_s"],
                   help="the learners' objective window start, s (elbow_jax.agents.objective.reward_weight)")
    p.add_argument("--early-weight", type=float, default=WINDOW["early_weight"],
                   help="the learners' weight of the rewards before the window")
    p.add_argument("--gain-lr-scale", type=float, default=GAIN_LR_SCALE,
                   help="pid_mlp: the log-gains' Adam step as a multiple of the residual's")
    p.add_argument("--residual-inputs", default=RESIDUAL_INPUTS,
                   help="pid_mlp: what the residual reads: all, reference, reference_error, reference_motion "
                   "(elbow_jax.agents.hybrid.RESIDUAL_INPUTS)")
    p.add_argument("--start-tuned", action="store_true",
                   help="pid_mlp: start the law at the PID tuned first (as the pid_tuned row; its time is counted)")
    p.add_argument("--start-blend", default="0",
                   help="pid_mlp with --start-tuned: start the log-gains this far from the tuned PID's toward the "
                   "paper design's (0: the tuned PID, 1: the paper design; exo_quick.py: comma-separated, a "
                   "compile each)")
    p.add_argument("--start-blend-kd", default=None,
                   help="pid_mlp with --start-tuned: the derivative gain's own blend (default: --start-blend's; "
                   "exo_quick.py: comma-separated, a compile each)")
    p.add_argument("--freeze-gains", action="store_true",
                   help="pid_mlp: train the residual alone, the law's gains held at their start")
    p.add_argument("--residual-filter-hz", type=float, default=0.0,
                   help="pid_mlp: a first-order low-pass on the residual's output at this cutoff, Hz (0: none)")
    p.add_argument("--residual-rate-scale", type=float, default=0.0,
                   help="pid_mlp: a training price on the residual's own torque rate, as a multiple of beta_rate")
    p.add_argument("--hf-price-hz", type=float, default=0.0,
                   help="pid_mlp: the cutoff of a training price on the motor torque's power above it, Hz (0: none)")
    p.add_argument("--beta-hf", default="0",
                   help="pid_mlp: that price's weight, 1/(N·m)^2 (exo_quick.py: comma-separated, one compile)")
    p.add_argument("--pick-hf-hz", type=float, default=0.0,
                   help="pid_mlp: score the torque's power above this cutoff in the in-scan best pick, Hz (0: the "
                   "pick as every learner's)")
    p.add_argument("--pick-hf-weight", default="0",
                   help="pid_mlp: that term's weight (exo_quick.py: comma-separated, one compile)")
    p.add_argument("--pick-ref-tuned", action="store_true",
                   help="pid_mlp with --pick-hf-hz: the pick charges each family's shortfall against the tuned PID's "
                   "RMS and power on its batch (the PID tuned first, as --start-tuned; its time is counted)")
    p.add_argument("--pick-ref-hf-factor", default="1",
                   help="pid_mlp with --pick-ref-tuned: the tuned PID's power share lowered by this factor in (0, 1] "
                   "inside the pick's shortfall term, a margin (1: none; exo_quick.py: comma-separated, one compile)")
    p.add_argument("--pick-ref-rms-factor", default="1",
                   help="pid_mlp with --pick-ref-tuned: the tuned PID's RMS lowered by this factor in (0, 1] inside "
                   "the pick's shortfall term, a margin (1: none; exo_quick.py: comma-separated, one compile)")
    p.add_argument("--eval-episodes", type=int, default=0,
                   help="the learners' in-scan evaluation episodes per family (0: the default, 16)")
    p.add_argument("--learner-beta-rate", type=float, default=None,
                   help="the learners' beta_rate, when it differs from the tuned laws' --beta-rate")
    p.add_argument("--which", default="best", help="the learners' parameters in the suite: best (the in-scan "
                   "pick) or final (exo_quick.py: both)")
    p.add_argument("--print-gains", action="store_true",
                   help="pid_mlp: print the law's gains at the start and end of training per seed, beside the tuned PID's")
    p.add_argument("--pick-ref-exo-only", action="store_true",
                   help="pid_mlp with --pick-ref-tuned: charge the shortfall on the exo suite's four families only "
                   "(not the paper family, which the mixture weights but no exo target scores)")
    p.add_argument("--print-pick-batch", action="store_true",
                   help="exo_quick.py with --pick-ref-tuned: print each row's picked parameters' median RMS and power "
                   "share on the pick's own batch, over the tuned PID's there")
    p.add_argument("--margin-episodes", type=int, default=16)
    p.add_argument("--out", default=str(RESULTS_DIR / "exo.md"))
    a = p.parse_args(argv)
    learners = tuple(x for x in a.learners.split(",") if x)
    counts = (a.seeds, a.other_seeds, a.patients, a.iterations, a.tuned_iters, a.margin_episodes)
    if min(counts) < 1 or not 0 <= a.spread < 1:
        _usage("counts must be >= 1 and 0 <= --spread < 1")
    if not learners or any(x not in LEARNERS for x in learners) or a.beta_rate < 0 or (a.learner_beta_rate or 0) < 0:
        _usage(f"--learners takes some of {','.join(LEARNERS)}; --beta-rate must be >= 0")
    if min(a.reward_window_s, a.early_weight) < 0 or not a.gain_lr_scale > 0:
        _usage("--reward-window-s and --early-weight must be >= 0, --gain-lr-scale > 0")
    if min(a.residual_filter_hz, a.residual_rate_scale, a.hf_price_hz) < 0:
        _usage("--residual-filter-hz, --residual-rate-scale and --hf-price-hz must be >= 0")
    for flag in ("beta_hf", "pick_hf_weight", "pick_ref_hf_factor", "pick_ref_rms_factor"):
        try:
            setattr(a, flag, tuple(float(x) for x in getattr(a, flag).split(",")))
        except ValueError:
            _usage(f"--{flag.replace('_', '-')} takes comma-separated numbers, got {getattr(a, flag)!r}")
        if not all(w >= 0 for w in getattr(a, flag)):  # also refuses nan
            _usage(f"--{flag.replace('_', '-')} must be >= 0")
    if not all(0 < f <= 1 for f in a.pick_ref_hf_factor + a.pick_ref_rms_factor):
        _usage("--pick-ref-hf-factor and --pick-ref-rms-factor must be within (0, 1]")
    if (a.pick_ref_hf_factor != (1.0,) or a.pick_ref_rms_factor != (1.0,)) and not a.pick_ref_tuned:
        _usage("--pick-ref-hf-factor and --pick-ref-rms-factor need --pick-ref-tuned")
    if not a.pick_hf_hz >= 0 or a.eval_episodes < 0:
        _usage("--pick-hf-hz and --eval-episodes must be >= 0")
    if a.pick_ref_tuned and not a.pick_hf_hz > 0:
        _usage("--pick-ref-tuned needs --pick-hf-hz > 0")
    if (a.print_pick_batch or a.pick_ref_exo_only) and not a.pick_ref_tuned:
        _usage("--print-pick-batch and --pick-ref-exo-only need --pick-ref-tuned")
    for flag in ("start_blend", "start_blend_kd"):  # a tuple of blends each; start_blend(_kd) the first
        text = getattr(a, flag)
        try:
            values = (None,) if text is None else tuple(float(x) for x in text.split(","))
        except ValueError:
            _usage(f"--{flag.replace('_', '-')} takes comma-separated numbers, got {text!r}")
        if not all(v is None or 0 <= v <= 1 for v in values):  # also refuses nan
            _usage("--start-blend and --start-blend-kd must be within [0, 1]")
        setattr(a, f"{flag}_values", values)
        setattr(a, flag, values[0])
    if a.start_blend_kd is not None and not a.start_tuned:
        _usage("--start-blend-kd needs --start-tuned")
    if a.which not in ("best", "final", "both"):
        _usage(f"--which must be best, final or both, got {a.which!r}")
    if a.residual_inputs not in ("all", "reference", "reference_error", "reference_motion"):
        _usage(f"--residual-inputs must be all, reference, reference_error or reference_motion, got "
               f"{a.residual_inputs!r}")
    a.learners = learners
    return a


def _usage(message: str):
    print(f"exo.py: error: {message}", file=sys.stderr)
    raise SystemExit(2)
