"""OpenSim Moco as an oracle: the optimal reach of the muscle-driven elbow, solved by direct collocation.

:func:`solve_reach` poses, on the model :func:`elbow_jax.muscles.opensim_model.build` makes
(the same arm26 elbow as the JAX model: DeGrooteFregly2016Muscle with rigid tendons, the same
path points; its ``PrescribedController`` removed, so the six excitations are the problem's
controls), a ``MocoStudy``:

- time fixed: t ∈ [0, T];
- states: θ ∈ [0, 2.2689] rad (arm26's elbow range), θ(0) = θ0, θ(T) = θ*; θ̇(0) = θ̇(T) = 0
  (rest at both ends, hard bounds); activations in [u_min, 1], all ``activation0`` at t = 0,
  free at T;
- controls: the six excitations, each in [u_min, u_max];
- cost: ``MocoControlGoal`` (weight 1, exponent 2), J = ∫₀ᵀ Σ_i u_i² dt;

and solves it with ``MocoCasADiSolver`` (Hermite-Simpson collocation on ``n_mesh_intervals``
uniform intervals, IPOPT with a limited-memory Hessian, finite-difference derivatives of the
model with sparsity detected from random points, serial). The problem is the one
:class:`elbow_jax.controllers.muscle_trajopt.Reach` states, except that there the end state
is a penalty. Requires ``opensim`` (the ``opensim`` extra); it is imported inside the functions.
"""

from __future__ import annotations

import time

import numpy as np

import elbow_jax.muscles.elbow as me
import elbow_jax.muscles.opensim_model as om

COORDINATE = "/jointset/elbow/elbow_flexion"
# arm26's r_elbow_flex range (0 to 130 degrees), as the angle's path bound.
THETA_RANGE_RAD = (0.0, 2.26893)
SPEED_BOUND_RAD_S = 50.0


def build_model(params: me.MuscleElbowParams | None = None):
    """(model, muscle names) of :func:`~elbow_jax.muscles.opensim_model.build` with its
    controller removed, so that Moco owns the excitations."""
    params = me.arm26() if params is None else params
    n = len(me.MUSCLE_NAMES)
    model, muscles, _ = om.build(params, [("constant", 0.05)] * n)
    model.updControllerSet().clearAndDestroy()
    model.finalizeConnections()
    return model, [m.getName() for m in muscles]


def _problem(study, model, names, theta0_rad, target_rad, duration_s, activation0, u_min, u_max):
    import opensim as osim

    problem = study.updProblem()
    problem.setModelAsCopy(model)
    problem.setTimeBounds(osim.MocoInitialBounds(0.0), osim.MocoFinalBounds(float(duration_s)))
    problem.setStateInfo(f"{COORDINATE}/value", osim.MocoBounds(*THETA_RANGE_RAD),
                         osim.MocoInitialBounds(float(theta0_rad)), osim.MocoFinalBounds(float(target_rad)))
    problem.setStateInfo(f"{COORDINATE}/speed", osim.MocoBounds(-SPEED_BOUND_RAD_S, SPEED_BOUND_RAD_S),
                         osim.MocoInitialBounds(0.0), osim.MocoFinalBounds(0.0))
    for name in names:
        problem.setStateInfo(f"/forceset/{name}/activation", osim.MocoBounds(float(u_min), 1.0),
                             osim.MocoInitialBounds(float(activation0)))
        problem.setControlInfo(f"/forceset/{name}", osim.MocoBounds(float(u_min), float(u_max)))
    problem.addGoal(osim.MocoControlGoal("effort", 1.0))
    return problem


def _solver(study, n_mesh_intervals, tolerance, max_iterations):
    solver = study.initCasADiSolver()
    solver.set_num_mesh_intervals(int(n_mesh_intervals))
    solver.set_transcription_scheme("hermite-simpson")
    solver.set_optim_convergence_tolerance(float(tolerance))
    solver.set_optim_constraint_tolerance(float(tolerance))
    solver.set_optim_max_iterations(int(max_iterations))
    solver.set_optim_sparsity_detection("random")  # 5-6x faster than the dense default here
    solver.set_optim_finite_difference_scheme("forward")
    solver.set_parallel(0)  # serial: one patient, one core, as the forward-simulation comparisons
    solver.set_verbosity(0)
    solver.set_optim_ipopt_print_level(0)
    return solver


def solve_reach(params: me.MuscleElbowParams | None = None, theta0_rad=0.2, target_rad=1.4, duration_s=0.6,
                activation0=0.01, u_min=0.01, u_max=1.0, n_mesh_intervals: int = 60, tolerance=1e-6,
                max_iterations: int = 1000) -> dict:
    """Solve the minimum-effort reach with Moco; returns a dict of numpy arrays and numbers.

    Args:
      params: a one-patient DeGroote :class:`~elbow_jax.muscles.elbow.MuscleElbowParams` on
        path geometry (default :func:`~elbow_jax.muscles.elbow.arm26`).
      theta0_rad, target_rad: start and end angle (rad), at rest.
      duration_s: the fixed time T (s).
      activation0: every activation at t = 0.
      u_min, u_max: excitation bounds (``u_min`` also bounds the activations below).
      n_mesh_intervals: uniform collocation intervals (Hermite-Simpson: 2 n + 1 grid points).
      tolerance: IPOPT's convergence and constraint tolerance.
      max_iterations: IPOPT's iteration cap.

    Returns:
      ``times_s`` (G,), ``theta`` and ``theta_dot`` (G,), ``activation`` and ``excitation``
      (G, n) in :data:`~elbow_jax.muscles.elbow.MUSCLE_NAMES` order on Moco's grid;
      ``objective`` (Moco's J, ∫ Σ u² dt by its quadrature), ``success``, ``status``,
      ``iterations``, ``solver_s`` (Moco's own solver duration), ``wall_s`` (the whole
      ``solve`` call, problem set-up included), ``n_mesh_intervals``.
    """
    import opensim as osim

    if getattr((me.arm26() if params is None else params).muscles, "compliant_tendon", False):
        raise ValueError("solve_reach poses the rigid-tendon problem (no tendon-force states)")
    model, names = build_model(params)
    study = osim.MocoStudy()
    study.setName("elbow_jax_reach")
    _problem(study, model, names, theta0_rad, target_rad, duration_s, activation0, u_min, u_max)
    _solver(study, n_mesh_intervals, tolerance, max_iterations)
    start = time.perf_counter()
    solution = study.solve()
    wall = time.perf_counter() - start
    solution.unseal()  # a failed solve is sealed; read it anyway and report success=False
    state = lambda path: np.asarray(solution.getStateMat(path)).ravel()
    control = lambda path: np.asarray(solution.getControlMat(path)).ravel()
    return {"times_s": np.asarray(solution.getTimeMat()).ravel(),
            "theta": state(f"{COORDINATE}/value"), "theta_dot": state(f"{COORDINATE}/speed"),
            "activation": np.stack([state(f"/forceset/{n}/activation") for n in names], axis=-1),
            "excitation": np.stack([control(f"/forceset/{n}") for n in names], axis=-1),
            "objective": float(solution.getObjective()), "success": bool(solution.success()),
            "status": str(solution.getStatus()), "iterations": int(solution.getNumIterations()),
            "solver_s": float(solution.getSolverDuration()), "wall_s": wall,
            "n_mesh_intervals": int(n_mesh_intervals)}


def hold_on_intervals(result: dict, duration_s, n_intervals: int):
    """Moco's excitations ``(n_intervals, n)`` as a zero-order hold: each interval takes the
    piecewise-linear control at its midpoint (the interval mean to second order), so the JAX
    model can replay and score Moco's solution."""
    dt = float(duration_s) / n_intervals
    mid = (np.arange(n_intervals) + 0.5) * dt
    u = result["excitation"]
    return np.stack([np.interp(mid, result["times_s"], u[:, i]) for i in range(u.shape[1])], axis=-1)


__all__ = ["COORDINATE", "THETA_RANGE_RAD", "build_model", "hold_on_intervals", "solve_reach"]
