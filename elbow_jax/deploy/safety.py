"""The safety envelope of a deployed 1-DOF controller: the spec's ``safety`` field, and :class:`Envelope`.

Like :mod:`elbow_jax.deploy.runtime`, this module imports only NumPy and the standard library; copy it beside
``runtime.py`` and ``spec_io.py`` onto the control computer.

The spec's ``safety`` is ``None`` (no envelope: the bare policy, what every spec written before the envelope
existed loads as) or a dict of these fields (missing ones take :data:`DEFAULTS`):

- ``theta_index``, ``theta_dot_index``: the observation entries holding θ (rad) and θ̇ (rad/s). Default: the
  positions of ``"theta_rad"`` and ``"theta_dot_rad_s"`` in ``obs_names``; a spec without those names must give them.
- ``theta_min_rad``, ``theta_max_rad`` (0.0, 2.6): the range of motion; the library's joint limits
  (``elbow_jax.env.EnvParams.theta_min/theta_max``, full extension to ≈149° of flexion).
- ``ramp_rad`` (0.2) and ``lookahead_s`` (0.5): the range-of-motion guard, a one-sided virtual wall on the predicted
  angle ``θp = θ + θ̇ · lookahead_s``. With ``u = clip((theta_max - θp) / ramp, -1, 1)``, the torque is at most
  ``torque_high · u`` for ``u >= 0`` (a torque toward the limit is scaled down linearly over the last ``ramp_rad``,
  none at it) and at most ``-torque_low · u`` (< 0: pushing back, full torque a ramp beyond) for ``u < 0``; the same,
  mirrored, at ``theta_min``. Inside the range that is a spring-damper wall of stiffness ``torque_max / ramp``
  (25 N·m/rad) and damping ``torque_max / ramp · lookahead_s`` that only ever bounds the policy's torque; a torque away
  from the limit (braking, returning) is never cut. ``lookahead_s`` defaults to I/b of the paper's patient
  (1 kg·m² / 2 N·m·s/rad): unpowered, the joint coasts θ̇ · I/b further. The range must exceed ``2 · ramp_rad``.
- ``theta_dot_max_rad_s`` (2π): ``|θ̇|`` above it is a *velocity fault*. Twice what the paper's patient reaches with
  |τ| ≤ 5 N·m inside the range ((5 N·m) / b = 2.5 rad/s): a trip means the plant or the sensor is not what the policy
  was trained on. Set it per patient.
- ``torque_rate_max_Nm_s`` (100) and ``dt_s`` (0.02, the env's control period): between two calls the torque moves
  at most ``torque_rate_max_Nm_s · dt_s`` (2 N·m per step: −5 → +5 N·m in 0.1 s; a bang-bang DQN would jump 10 N·m in
  one step, 500 N·m/s). The controller starts from 0 N·m. A fault drops the torque to 0 at once, not rate-limited.
- ``watchdog_repeats`` (10; 0: off): the ``watchdog_repeats``-th observation in a row bitwise equal to the one
  before it is a *watchdog fault* (a stale sensor or a stuck bus; 0.2 s at 50 Hz). A perfectly still joint read by
  a quantising encoder with a constant reference also repeats; turn it off there or put a counter in the observation.
- ``latch`` (True): a velocity or watchdog fault holds the torque at 0 N·m until :meth:`Envelope.reset`; with
  ``False`` it clears as soon as the condition does (and the torque ramps up again from 0 at the rate limit).

A non-finite observation or network output gives 0 N·m for that call (fault code 1, never latched: the fault flag of
the bare policy). Fault codes are bits: :data:`FAULT_NONFINITE` 1, :data:`FAULT_VELOCITY` 2, :data:`FAULT_WATCHDOG` 4.

One step, in this order and in float32 (the C export repeats it operation for operation): the watchdog and velocity
checks (a fault: 0 N·m, the policy is not run), the policy's clamped torque, the range-of-motion guard, the rate limit.
The envelope is for a 1-DOF joint: ``action_dim`` must be 1.
"""

from __future__ import annotations

import math

import numpy as np

FAULT_NONFINITE, FAULT_VELOCITY, FAULT_WATCHDOG = 1, 2, 4
THETA_NAME, THETA_DOT_NAME = "theta_rad", "theta_dot_rad_s"
DEFAULTS = {"theta_min_rad": 0.0, "theta_max_rad": 2.6, "ramp_rad": 0.2, "lookahead_s": 0.5,
            "theta_dot_max_rad_s": 2 * math.pi, "torque_rate_max_Nm_s": 100.0, "dt_s": 0.02,
            "watchdog_repeats": 10, "latch": True}
_FLOATS = ("theta_min_rad", "theta_max_rad", "ramp_rad", "lookahead_s", "theta_dot_max_rad_s",
           "torque_rate_max_Nm_s", "dt_s")
_F32 = np.float32


def _index(value, name: str, obs_names: list) -> int:
    if value is None:
        if name == "theta_index" and THETA_NAME in obs_names:
            return obs_names.index(THETA_NAME)
        if name == "theta_dot_index" and THETA_DOT_NAME in obs_names:
            return obs_names.index(THETA_DOT_NAME)
        raise ValueError(f"spec: safety.{name} is needed: obs_names {obs_names} name no "
                         f"{THETA_NAME if name == 'theta_index' else THETA_DOT_NAME!r}")
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not 0 <= value < len(obs_names):
        raise ValueError(f"spec: safety.{name} must be an int in [0, {len(obs_names)}), got {value!r}")
    return int(value)


def validate_safety(safety, obs_names: list, action_dim: int) -> dict | None:
    """The checked ``safety`` field (``None`` stays ``None``; defaults filled in, indices resolved); ``ValueError``."""
    if safety is None:
        return None
    if not isinstance(safety, dict):
        raise ValueError(f"spec: safety must be a dict or None, got {type(safety).__name__}")
    unknown = sorted(set(safety) - set(DEFAULTS) - {"theta_index", "theta_dot_index"})
    if unknown:
        raise ValueError(f"spec: safety has unknown fields {unknown}")
    if action_dim != 1:
        raise ValueError(f"spec: the safety envelope is for a 1-DOF joint (action_dim 1), this spec has {action_dim}")
    out = {"theta_index": _index(safety.get("theta_index"), "theta_index", list(obs_names)),
           "theta_dot_index": _index(safety.get("theta_dot_index"), "theta_dot_index", list(obs_names))}
    for key in _FLOATS:
        v = safety.get(key, DEFAULTS[key])
        if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)) or not math.isfinite(v):
            raise ValueError(f"spec: safety.{key} must be a finite number, got {v!r}")
        out[key] = float(v)
    for key in ("ramp_rad", "theta_dot_max_rad_s", "torque_rate_max_Nm_s", "dt_s"):
        if not out[key] > 0:
            raise ValueError(f"spec: safety.{key} must be > 0, got {out[key]!r}")
    if out["lookahead_s"] < 0:
        raise ValueError(f"spec: safety.lookahead_s must be >= 0, got {out['lookahead_s']!r}")
    if not out["theta_max_rad"] - out["theta_min_rad"] > 2 * out["ramp_rad"]:
        raise ValueError("spec: safety.theta_min_rad must be < safety.theta_max_rad - 2 * safety.ramp_rad")
    n = safety.get("watchdog_repeats", DEFAULTS["watchdog_repeats"])
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
        raise ValueError(f"spec: safety.watchdog_repeats must be an int >= 0, got {n!r}")
    latch = safety.get("latch", DEFAULTS["latch"])
    if not isinstance(latch, bool):
        raise ValueError(f"spec: safety.latch must be true or false, got {latch!r}")
    return out | {"watchdog_repeats": int(n), "latch": latch}


def from_metadata(metadata: dict) -> dict:
    """:data:`DEFAULTS` with ``dt_s``, the joint limits and ``lookahead_s`` = I/b taken from a learner spec's
    ``metadata["hparams"]`` (``env.dt``, ``env.theta_min``, ``env.theta_max``, ``env.physics.inertia / damping``)."""
    hp = (metadata or {}).get("hparams") or {}
    out = dict(DEFAULTS)
    for key, name in (("dt_s", "env.dt"), ("theta_min_rad", "env.theta_min"), ("theta_max_rad", "env.theta_max")):
        if isinstance(hp.get(name), (int, float)) and not isinstance(hp.get(name), bool):
            out[key] = float(hp[name])
    inertia, damping = hp.get("env.physics.inertia"), hp.get("env.physics.damping")
    if isinstance(inertia, (int, float)) and isinstance(damping, (int, float)) and damping > 0:
        out["lookahead_s"] = float(inertia) / float(damping)
    return out


class Envelope:
    """The stateful envelope of a checked ``safety`` dict around a 1-DOF torque (N·m) in ``[torque_low, torque_high]``.

    State: the last torque (N·m), the last observation and its repeat count, the latched fault code.
    Use :meth:`step` with any stateless ``policy(obs) -> (1,)`` torque (the NumPy network, an ONNX session, ...).
    """

    def __init__(self, safety: dict, torque_low_Nm, torque_high_Nm, obs_dim: int):
        s = safety
        self.safety = s
        self._i, self._j = s["theta_index"], s["theta_dot_index"]
        self._lo, self._hi = _F32(np.asarray(torque_low_Nm).reshape(-1)[0]), _F32(np.asarray(torque_high_Nm).reshape(-1)[0])
        self._th_min, self._th_max = _F32(s["theta_min_rad"]), _F32(s["theta_max_rad"])
        self._ramp, self._look = _F32(s["ramp_rad"]), _F32(s["lookahead_s"])
        self._vmax = _F32(s["theta_dot_max_rad_s"])
        self.max_step_Nm = _F32(_F32(s["torque_rate_max_Nm_s"]) * _F32(s["dt_s"]))
        self._n_rep, self._latch = s["watchdog_repeats"], s["latch"]
        self._prev = np.zeros(obs_dim, _F32)
        self.reset()

    def reset(self) -> None:
        """Forget the past: torque 0 N·m, no previous observation, no latched fault."""
        self.tau_prev_Nm, self.repeats, self.latched, self._has_prev = _F32(0.0), 0, 0, False

    def check(self, obs: np.ndarray) -> int:
        """The fault code of ``obs`` (float32 ``(obs_dim,)``) with the latched one; updates the watchdog state."""
        if not np.isfinite(obs).all():
            self.repeats, self._has_prev = 0, False
            return FAULT_NONFINITE | self.latched
        self.repeats = self.repeats + 1 if self._has_prev and np.array_equal(obs, self._prev) else 0
        self._prev[:], self._has_prev = obs, True
        code = FAULT_WATCHDOG if self._n_rep and self.repeats >= self._n_rep else 0
        if abs(obs[self._j]) > self._vmax:
            code |= FAULT_VELOCITY
        if self._latch:
            self.latched |= code
        return code | self.latched

    def limit(self, obs: np.ndarray, tau_Nm) -> np.float32:
        """The guarded, rate-limited torque (N·m) of a fault-free call with the policy's clamped ``tau_Nm``."""
        tau = _F32(tau_Nm)
        theta_p = _F32(obs[self._i] + _F32(obs[self._j] * self._look))
        up = min(max(_F32((self._th_max - theta_p) / self._ramp), _F32(-1.0)), _F32(1.0))
        down = min(max(_F32((theta_p - self._th_min) / self._ramp), _F32(-1.0)), _F32(1.0))
        tau = min(tau, _F32((self._hi if up >= 0 else -self._lo) * up))
        tau = max(tau, _F32((self._lo if down >= 0 else -self._hi) * down))
        tau = max(min(tau, _F32(self.tau_prev_Nm + self.max_step_Nm)), _F32(self.tau_prev_Nm - self.max_step_Nm))
        self.tau_prev_Nm = tau
        return tau

    def step(self, obs, policy) -> tuple[np.ndarray, int]:
        """``(torque (1,) float32 N·m, fault code)`` for one control period: ``policy(obs)`` inside the envelope.

        ``policy`` returns the clamped torque, or a non-finite one for a network fault (code 1).
        """
        obs = np.asarray(obs, _F32).reshape(-1)
        code = self.check(obs)
        if not code:
            tau = _F32(np.asarray(policy(obs), _F32).reshape(-1)[0])
            if math.isfinite(tau):
                return np.array([self.limit(obs, tau)], _F32), 0
            code = FAULT_NONFINITE
        self.tau_prev_Nm = _F32(0.0)
        return np.zeros(1, _F32), code


class EnvelopedPolicy:
    """A stateful controller ``obs -> torque (1,)`` (N·m): a stateless ``policy`` wrapped in the envelope of ``spec``.

    ``spec`` needs ``safety`` (checked), ``torque_low_Nm``, ``torque_high_Nm`` and ``obs_dim``: a validated spec or the
    summary an ONNX export carries. For an ONNX file::

        sess = onnxruntime.InferenceSession("elbow_policy.onnx")
        summary = json.loads(sess.get_modelmeta().custom_metadata_map["elbow_jax.controller"])
        ctrl = EnvelopedPolicy(lambda o: sess.run(None, {"obs": o[None]})[0][0], summary)
        tau_Nm = ctrl(obs)[0]; ctrl.last_code  # 0, or the fault bits

    The ONNX bare policy gives 0 N·m for a non-finite input, not NaN: the wrapper's code-1 check catches the input.
    """

    def __init__(self, policy, spec: dict):
        safety = validate_safety(spec["safety"], list(spec.get("obs_names") or []) or
                                 [f"obs_{i}" for i in range(spec["obs_dim"])], 1)
        self.envelope = Envelope(safety, spec["torque_low_Nm"], spec["torque_high_Nm"], spec["obs_dim"])
        self.policy, self.last_code = policy, 0

    def reset(self) -> None:
        self.envelope.reset()
        self.last_code = 0

    def __call__(self, obs) -> np.ndarray:
        tau, self.last_code = self.envelope.step(obs, self.policy)
        return tau


__all__ = ["DEFAULTS", "FAULT_NONFINITE", "FAULT_VELOCITY", "FAULT_WATCHDOG", "validate_safety", "from_metadata",
           "Envelope", "EnvelopedPolicy"]
