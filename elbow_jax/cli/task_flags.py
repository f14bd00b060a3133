"""The rehabilitation front-end flags (``--task``, ``--patients``, ``--obs``, realism) as env options.

:func:`env_options_from_flags` turns the flag values (strings as typed, or numbers)
into ``(ElbowEnv kwargs, EnvParams.replace kwargs)``; :data:`FLAGS` is the help text.
Every bad value is a ``ValueError`` naming its flag.
"""

from __future__ import annotations

import numpy as np

from elbow_jax.env.tasks import FAMILIES, START_MODES, family

FLAGS = {
    "--task": "movements: paper (default), steps, reaches, sinusoids, submovements, recorded, mixed",
    "--targets": "range of motion LOW:HIGH in rad [0.1:2.2]",
    "--start": "start state: rest, range, reference [per task]",
    "--recorded": "CSV of time_s,angle_rad for --task recorded",
    "--patients": "per-episode patients: 0 (the paper's), SPREAD (uniform ±, e.g. 0.3), lognormal:SIGMA, "
                  "anthro[:MKG-MKG:HM-HM][:SPREAD]",
    "--stiffness": "passive stiffness range LOW:HIGH in N·m/rad [0:0]",
    "--rest-angle": "resting angle range LOW:HIGH in rad [0:0]",
    "--obs": "observation: paper, rates, preview[:K]",
    "--delay-steps": "control delay in steps [0]",
    "--noise-theta": "sensor noise std on θ, rad [0]",
    "--noise-theta-dot": "sensor noise std on θ̇, rad/s [0]",
    "--rate-limit": "torque-rate limit, N·m/s (0: off) [0]",
    "--lag": "actuator lag time constant, s (0: off; 3.7 Hz: 0.043) [0]",
    "--volitional": "volitional torque amplitude, N·m [0]",
    "--exo": "exoskeleton preset (on/off): 14-bit encoder, filtered-difference velocity, 1-step delay, 3.7 Hz "
             "series-elastic lag, 100 N·m/s rate limit, unmodelled friction (elbow_jax.env.exo.EXO_PRESET; "
             "--lag/--rate-limit/--delay-steps override its values) [off]",
    "--exo-spread": "with --exo: each device value drawn per episode uniformly within ±S of it, 0 <= S < 1 [0]",
    "--integral": "also observe ∫e dt as z/Z, clipped to ±Z rad·s, integrating only while |e| <= B rad "
                  "(anti-windup): Z[:B] (0: off; no B: always integrate) [0]",
    "--residual": "learn a correction added to a classical controller: none, pid, ct (the suite's PID or "
                  "nominal computed torque; such runs cannot be exported) [none]",
    "--residual-scale": "the correction's range as a fraction of the torque bound, in (0, 1] [1]",
}


def _pair(flag: str, text: str, sep: str = ":") -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in str(text).split(sep))
    except ValueError:
        raise ValueError(f"{flag} must be LOW{sep}HIGH (numbers), got {text!r}") from None
    if not (np.isfinite(lo) and np.isfinite(hi)) or lo > hi:
        raise ValueError(f"{flag} must be finite with LOW <= HIGH, got {text!r}")
    return lo, hi


def _number(flag: str, text, low: float = 0.0) -> float:
    try:
        v = float(text)
    except (TypeError, ValueError):
        raise ValueError(f"{flag} must be a number, got {text!r}") from None
    if not np.isfinite(v) or v < low:
        raise ValueError(f"{flag} must be a finite number >= {low}, got {text!r}")
    return v


def _switch(flag: str, text) -> bool:
    """An on/off flag value: on, true, 1, yes (and a bare flag's True) or off, false, 0, no, none."""
    value = str(text).strip().lower()
    if value in ("on", "true", "1", "yes"):
        return True
    if value in ("off", "false", "0", "no", "none"):
        return False
    raise ValueError(f"--exo must be on or off, got {text!r}")


def population_from_flag(text: str, stiffness=None, rest_angle=None):
    """``--patients`` as a :class:`~elbow_jax.env.patients.Population` (None for the paper's patient)."""
    import elbow_jax.env.patients as patients

    extra = {}
    if stiffness is not None:
        extra["stiffness_low"], extra["stiffness_high"] = _pair("--stiffness", stiffness)
    if rest_angle is not None:
        extra["rest_angle_low_rad"], extra["rest_angle_high_rad"] = _pair("--rest-angle", rest_angle)
    text = str(text).strip()
    try:
        if text.startswith("anthro"):
            parts = text.split(":")[1:]
            kwargs = {}
            if parts and "-" in parts[0]:
                kwargs["body_mass_kg"] = _pair("--patients", parts.pop(0), "-")
            if parts and "-" in parts[0]:
                kwargs["height_m"] = _pair("--patients", parts.pop(0), "-")
            if parts:
                kwargs["spread"] = _number("--patients", parts.pop(0))
            if parts:
                raise ValueError(f"--patients: too many parts in {text!r}")
            return patients.anthropometric_range(**kwargs, **extra)
        if text.startswith("lognormal:"):
            return patients.lognormal(_number("--patients", text.split(":", 1)[1]), **extra)
        spread = _number("--patients", text)
        if spread == 0 and not extra:
            return None
        return patients.uniform(spread, **extra)
    except ValueError as err:
        msg = str(err)
        raise ValueError(msg if msg.startswith("--patients") else f"--patients: {msg}") from None


def env_options_from_flags(task: str = "paper", targets=None, start=None, recorded=None, patients="0",
                           stiffness=None, rest_angle=None, obs: str = "paper", delay_steps=0, noise_theta=0.0,
                           noise_theta_dot=0.0, rate_limit=0.0, lag=0.0, volitional=0.0, integral=0.0,
                           residual="none", residual_scale=1.0, exo="off", exo_spread=0.0) -> tuple[dict, dict]:
    """``(ElbowEnv kwargs, EnvParams.replace kwargs)`` of the front-end flags in :data:`FLAGS` (strings or numbers).

    The defaults give ``({}, {})``-equivalent options: the paper's MDP. ``ValueError``
    names the flag on a bad value (the front end prints it and exits 2).
    """
    import elbow_jax.env.realism as realism
    from elbow_jax.env.references import Recorded

    env_kwargs: dict = {}
    obs = str(obs)
    mode, _, k = obs.partition(":")
    if mode not in ("paper", "rates", "preview") or (k and mode != "preview"):
        raise ValueError(f"--obs must be paper, rates or preview[:K], got {obs!r}")
    if mode != "paper":
        env_kwargs["obs"] = mode
    if k:
        if not k.isdigit() or int(k) < 1:
            raise ValueError(f"--obs preview:K needs an integer K >= 1, got {obs!r}")
        env_kwargs["preview_steps"] = int(k)
    delay = _number("--delay-steps", delay_steps)
    if delay != int(delay):
        raise ValueError(f"--delay-steps must be an integer >= 0, got {delay_steps!r}")
    exo_on = _switch("--exo", exo)
    spread = _number("--exo-spread", exo_spread)
    if spread >= 1:
        raise ValueError(f"--exo-spread must be in [0, 1), got {exo_spread!r}")
    if spread and not exo_on:
        raise ValueError("--exo-spread needs --exo")
    if delay or exo_on:
        env_kwargs["delay_steps"] = int(delay) if delay else 1  # the exoskeleton's one step of computation
    z_text, _, band_text = str(integral).partition(":")
    z_max = _number("--integral", z_text)
    band = _number("--integral", band_text) if band_text else 0.0
    if band and not z_max:
        raise ValueError(f"--integral Z:B needs Z > 0, got {integral!r}")
    if z_max:
        env_kwargs["integral_max_rad_s"] = z_max
    if band:
        env_kwargs["integral_band_rad"] = band
    if str(residual) not in ("none", "pid", "ct"):
        raise ValueError(f"--residual must be none, pid or ct, got {residual!r}")
    scale = _number("--residual-scale", residual_scale)
    if not 0 < scale <= 1:
        raise ValueError(f"--residual-scale must be in (0, 1], got {residual_scale!r}")
    if str(residual) != "none":
        env_kwargs["residual"] = str(residual)
        if scale != 1:
            env_kwargs["residual_scale"] = scale
    elif scale != 1:
        raise ValueError("--residual-scale needs --residual pid or ct")

    changes: dict = {}
    overrides = {}
    if targets is not None:
        overrides["range_low_rad"], overrides["range_high_rad"] = _pair("--targets", targets)
    if start is not None:
        if start not in START_MODES:
            raise ValueError(f"--start must be one of {START_MODES}, got {start!r}")
        overrides["start_mode"] = START_MODES.index(start)
    if recorded is not None:
        overrides["recorded"] = Recorded.from_csv(recorded)
    if task not in FAMILIES + ("mixed",):
        raise ValueError(f"--task must be one of {FAMILIES + ('mixed',)}, got {task!r}")
    if task == "recorded" and recorded is None:
        raise ValueError("--task recorded needs --recorded CSV")
    if task != "paper" or overrides:
        try:
            changes["task"] = family(task, **overrides)
        except ValueError as err:
            raise ValueError(f"--targets/--start: {err}") from None
    population = population_from_flag(patients, stiffness, rest_angle)
    if population is not None:
        changes["population"] = population
    values = {"noise_theta_rad": _number("--noise-theta", noise_theta),
              "noise_theta_dot_rad_s": _number("--noise-theta-dot", noise_theta_dot),
              "rate_limit_nm_s": _number("--rate-limit", rate_limit), "lag_s": _number("--lag", lag),
              "volitional_nm": _number("--volitional", volitional)}
    if exo_on:
        from elbow_jax.env.exo import EXO_PRESET

        device = EXO_PRESET.replace(spread=spread)
        for name, flag in (("lag_s", "lag_s"), ("rate_limit_nm_s", "rate_limit_nm_s")):
            if values[flag] > 0:  # the flag's value replaces the preset's
                device = device.replace(**{name: values.pop(flag)})
            else:
                values.pop(flag)
        changes["realism"] = realism.Realism(**values, exo=device).validate()
    elif any(v > 0 for v in values.values()):
        changes["realism"] = realism.Realism(**values).validate()
    return env_kwargs, changes
