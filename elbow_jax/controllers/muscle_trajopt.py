"""Trajectory optimization of the muscle-driven elbow: the six excitations that make a reach.

The problem (:class:`Reach`) is the one :mod:`elbow_jax.muscles.moco` hands OpenSim Moco:
from rest at ``theta0_rad`` (every activation at ``activation0``) to rest at ``target_rad`` in
a fixed time ``duration_s``, the excitations ``u`` of the six arm26 muscles the only inputs,
each within ``[u_min, u_max]`` (Moco's excitation bounds, [0.01, 1]), minimising the effort of
Moco's ``MocoControlGoal`` plus end-state penalties::

    J(u) = Σ_k Σ_i u_ki² Δt  +  w_θ (θ_N − θ*)²  +  w_v θ̇_N²

``u`` is held over each of ``n_intervals`` control intervals of Δt = duration / n_intervals
(zero-order hold), and the state comes from :func:`elbow_jax.muscles.elbow.rollout` (RK4 in
``n_substeps`` parts per interval). Moco imposes the end state as hard bounds; here it is a
penalty (``w_theta``, ``w_speed``), so the end state misses by a little: report it.

Single shooting: ``u = u_min + (u_max − u_min) σ(z)`` (every iterate inside the bounds) and
``z`` is optimised by optax L-BFGS (:func:`elbow_jax.controllers.optim.lbfgs_minimize`) on
exact gradients through the model, in one ``jax.jit``.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
from flax import struct

import elbow_jax.muscles.elbow as me
from elbow_jax.controllers.optim import lbfgs_minimize


@struct.dataclass
class Reach:
    """A point-to-point reach of the muscle-driven elbow in fixed time.

    Attributes:
      theta0_rad: start angle (rad), at rest.
      target_rad: end angle (rad), to be reached at rest.
      duration_s: the fixed movement time T (s).
      activation0: every muscle's activation at t = 0.
      u_min, u_max: excitation bounds (Moco's defaults for a muscle: 0.01 and 1).
      w_theta: end-angle penalty weight (1/rad²).
      w_speed: end-speed penalty weight (s²/rad²).
      n_intervals: control intervals (static).
      n_substeps: RK4 steps per interval (static; keep T / (n_intervals n_substeps) ≤ 5 ms).
    """

    theta0_rad: jax.Array = 0.2
    target_rad: jax.Array = 1.4
    duration_s: jax.Array = 0.6
    activation0: jax.Array = 0.01
    u_min: jax.Array = 0.01
    u_max: jax.Array = 1.0
    w_theta: jax.Array = 100.0
    w_speed: jax.Array = 10.0
    n_intervals: int = struct.field(pytree_node=False, default=60)
    n_substeps: int = struct.field(pytree_node=False, default=2)

    @property
    def dt_s(self):
        """The control interval Δt (s)."""
        return self.duration_s / self.n_intervals


@struct.dataclass
class MuscleTrajOptResult:
    """An optimised excitation sequence.

    Attributes:
      excitation: ``(N, n)`` excitations, one row per control interval, within the bounds.
      states: ``(N + 1, 2 + n)`` states ``[θ, θ̇, a_1..a_n]`` at t = 0, Δt, ..., T.
      times_s: ``(N + 1,)`` the times of ``states`` (s).
      cost: ``J`` of ``excitation``.
      effort: Σ u² Δt, the part of ``J`` that Moco's ``MocoControlGoal`` measures.
      final_error_rad: θ_N − θ*.
      final_speed_rad_s: θ̇_N.
      cost_history: ``J`` before each L-BFGS step.
    """

    excitation: jax.Array
    states: jax.Array
    times_s: jax.Array
    cost: jax.Array
    effort: jax.Array
    final_error_rad: jax.Array
    final_speed_rad_s: jax.Array
    cost_history: jax.Array


def initial_state(problem: Reach, n_muscles: int = len(me.MUSCLE_NAMES), dtype=None):
    """``[θ0, 0, a0, ..., a0]``: the reach's start at rest."""
    return me.initial_state(problem.theta0_rad, 0.0, problem.activation0, n_muscles, dtype)


def trajectory(excitation, params: me.MuscleElbowParams, problem: Reach):
    """States ``(N + 1, 2 + n)`` of holding each row of ``excitation`` ``(N, n)`` for Δt."""
    excitation = jnp.asarray(excitation)
    x0 = initial_state(problem, excitation.shape[-1], excitation.dtype)
    # Substeps as scan steps of one RK4 (not elbow.step's unrolled loop): the same states, and
    # the compiled program holds one copy of the model however many substeps there are.
    fine = jnp.repeat(excitation, problem.n_substeps, axis=0)
    taus = jnp.zeros(fine.shape[:1], excitation.dtype)
    states = me.rollout(x0, taus, fine, params, problem.dt_s / problem.n_substeps, 1)
    return states[::problem.n_substeps]


def cost_terms(excitation, params: me.MuscleElbowParams, problem: Reach) -> dict:
    """``effort`` (Σ u² Δt), ``terminal`` (the two penalties), ``cost`` (their sum), the end
    state's ``final_error_rad`` and ``final_speed_rad_s``, and the ``states``."""
    excitation = jnp.asarray(excitation)
    states = trajectory(excitation, params, problem)
    effort = jnp.sum(excitation ** 2) * problem.dt_s
    err = states[-1, 0] - problem.target_rad
    speed = states[-1, 1]
    terminal = problem.w_theta * err ** 2 + problem.w_speed * speed ** 2
    return {"effort": effort, "terminal": terminal, "cost": effort + terminal,
            "final_error_rad": err, "final_speed_rad_s": speed, "states": states}


def cost(excitation, params: me.MuscleElbowParams, problem: Reach):
    """``J`` of ``excitation`` ``(N, n)`` (taken as given: not clipped to the bounds)."""
    return cost_terms(excitation, params, problem)["cost"]


def excitation_from_logits(z, problem: Reach):
    """``u_min + (u_max − u_min) σ(z)``: unconstrained ``z`` to excitations inside the bounds."""
    return problem.u_min + (problem.u_max - problem.u_min) * jax.nn.sigmoid(z)


def logits_from_excitation(u, problem: Reach):
    """The inverse of :func:`excitation_from_logits` (``u`` strictly inside the bounds)."""
    frac = (jnp.asarray(u) - problem.u_min) / (problem.u_max - problem.u_min)
    return jnp.log(frac) - jnp.log1p(-frac)


@partial(jax.jit, static_argnames=("n_iter",))
def solve(z0, params: me.MuscleElbowParams, problem: Reach, n_iter: int = 300):
    """(excitation ``(N, n)``, cost history ``(n_iter,)``): ``n_iter`` (static) L-BFGS steps on
    :func:`cost` from the logits ``z0``. Pure and jitted; pass ``params`` through
    :func:`~elbow_jax.muscles.elbow.prepare` first (hinge paths: the same model, faster)."""
    loss = lambda z: cost(excitation_from_logits(z, problem), params, problem)
    z, history = lbfgs_minimize(loss, z0, n_iter)
    return excitation_from_logits(z, problem), history


def optimize(params: me.MuscleElbowParams | None = None, problem: Reach | None = None,
             init_excitation=None, n_iter: int = 300) -> MuscleTrajOptResult:
    """Minimise :func:`cost` over the excitations with ``n_iter`` L-BFGS steps.

    ``params`` default :func:`~elbow_jax.muscles.elbow.arm26` (path geometry is replaced by its
    exact hinge form); ``init_excitation`` (scalar or ``(N, n)``, strictly inside the bounds;
    default 0.05) is the starting sequence. The dtype follows ``params`` (float64 under
    ``jax.enable_x64`` gives the tightest optimum).
    """
    params = me.arm26() if params is None else params
    problem = Reach() if problem is None else problem
    if problem.n_intervals < 1 or problem.n_substeps < 1:
        raise ValueError(f"n_intervals and n_substeps must be >= 1, got {problem.n_intervals}, {problem.n_substeps}")
    if getattr(params.muscles, "compliant_tendon", False):
        raise ValueError("muscle_trajopt needs rigid tendons (its state is [θ, θ̇, a])")
    force = jnp.asarray(params.muscles.max_isometric_force_n)
    shape = (problem.n_intervals, force.shape[-1])
    u0 = jnp.broadcast_to(jnp.asarray(0.05 if init_excitation is None else init_excitation, force.dtype), shape)
    if not bool(jnp.all((u0 > problem.u_min) & (u0 < problem.u_max))):
        raise ValueError("init_excitation must lie strictly inside [u_min, u_max]")
    params = me.prepare(params)
    u, history = solve(logits_from_excitation(u0, problem), params, problem, n_iter)
    return summarize(u, params, problem, history)


def summarize(excitation, params: me.MuscleElbowParams, problem: Reach, cost_history=None) -> MuscleTrajOptResult:
    """:class:`MuscleTrajOptResult` of playing ``excitation`` ``(N, n)`` (any source: Moco's too)."""
    terms = cost_terms(excitation, me.prepare(params), problem)
    n = terms["states"].shape[0]
    history = jnp.zeros((0,)) if cost_history is None else cost_history
    return MuscleTrajOptResult(excitation=jnp.asarray(excitation), states=terms["states"],
                               times_s=jnp.arange(n) * problem.dt_s, cost=terms["cost"],
                               effort=terms["effort"], final_error_rad=terms["final_error_rad"],
                               final_speed_rad_s=terms["final_speed_rad_s"], cost_history=history)


__all__ = [
    "MuscleTrajOptResult",
    "Reach",
    "cost",
    "cost_terms",
    "excitation_from_logits",
    "initial_state",
    "logits_from_excitation",
    "optimize",
    "solve",
    "summarize",
    "trajectory",
]
