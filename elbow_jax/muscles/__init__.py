"""Hill-type muscles and the muscle-driven elbow (issue 21).

``curves`` (DeGroote-Fregly 2016 and MuJoCo muscle curves), ``activation`` (first-order
activation dynamics), ``geometry`` (path lengths and moment arms), ``elbow`` (the model), ``batch``
(many patients at once, patients innermost), ``person`` (spasticity, tone, weakness, intent).
The validation against OpenSim (``opensim_model``) and MuJoCo (``mujoco_model``) import
their simulators and are not imported here.
"""

import elbow_jax.muscles.activation as activation
import elbow_jax.muscles.batch as batch
import elbow_jax.muscles.curves as curves
import elbow_jax.muscles.geometry as geometry
import elbow_jax.muscles.person as person
from elbow_jax.muscles.elbow import (MUSCLE_NAMES, MuscleElbowParams, MujocoMuscleParams,
                                     MuscleParams, arm26, derivative, initial_state, muscle_forces,
                                     muscle_torque, prepare, rollout,
                                     scale_to_segment, simulate, step, weaken)
from elbow_jax.muscles.batch import rollout_patients
from elbow_jax.muscles.geometry import (HingeGeometry, PathGeometry, PolynomialGeometry, TabulatedGeometry,
                                        length_and_moment_arm, moment_arm, muscle_tendon_length)

__all__ = ["activation", "batch", "person", "curves", "geometry", "MUSCLE_NAMES", "MuscleElbowParams",
           "MujocoMuscleParams", "MuscleParams", "arm26", "derivative", "initial_state",
           "muscle_forces", "muscle_torque", "prepare", "rollout", "rollout_patients", "scale_to_segment", "simulate", "step",
           "weaken", "HingeGeometry", "PathGeometry", "PolynomialGeometry", "TabulatedGeometry", "length_and_moment_arm", "moment_arm",
           "muscle_tendon_length"]
