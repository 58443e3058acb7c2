# The safety filter of docs/api.md's four-joint arm (models/arm4.urdf), as a
# SafetyFilterConfig (ptsf_drake/config.py). Load it with
#   config = ptsf.LoadSafetyFilterConfig(path)
# (or pydrake.common.yaml.yaml_load_typed(schema=ptsf.SafetyFilterConfig,
# filename=path)) and add the filter with
#   ptsf.ApplySafetyFilterConfig(config, builder, plant,
#                                nominal_torque=controller_torque_port)
# Lengths in metres, angles in radians, times in seconds.

# PTSf (eq. 12): the prescribed time T and the gains. An ESf instead:
#   schedule: !Esf {rho: 4.0}
schedule: !Ptsf
  T: 3.0
  c: 4.0
  mu2_max: 6.25
  blend: 2.5

# Every obstacle is guarded on every control point (radius_m grows the
# obstacle for that point: the link's radius).
control_points:
  - {frame: tool, p_BQ_m: [0.0, 0.0, 0.0], radius_m: 0.0}
  - {frame: link4, p_BQ_m: [0.0, 0.0, 0.0], radius_m: 0.0}
obstacles:
  - !SphereObstacle {center_m: [0.69, 0.0, 0.46], radius_m: 0.12, name: ball}
  - !PlaneObstacle {normal: [0.0, 0.0, 1.0], offset_m: 0.05, name: table}
  # Also: !BoxObstacle {center_m, half_extents_m, rpy_rad, clearance_m,
  # smoothing_m}, !CapsuleObstacle {start_m, end_m, radius_m, smoothing_m},
  # !CylinderObstacle {start_m, end_m, radius_m, clearance_m, smoothing_m}.

# Lower and upper rows for every joint, 0.1 rad inside the model's limits.
joint_limits: {margin_rad: 0.1}

# Obstacles from the SceneGraph's proximity geometry instead (or as well):
# scene_barriers: {robot_instances: [arm4], margin_m: 0.0}

# Robustness (docs/robustness.md), all off here:
margin_rad_s2: 0.0                 # eps: the rows withstand this acceleration error
# torque_limits: {}                # the model's effort limits ({lower: [...], upper: [...]})
# disturbance_observer: {gain_per_s: [50.0]}

period_s: 0.001                    # the filter's sampling period
solver: daqp                       # daqp, osqp, clarabel, scs, gurobi, mosek
