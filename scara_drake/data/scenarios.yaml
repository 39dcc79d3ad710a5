# The packaged scenarios of scara_drake (scara-drake scenarios lists them).
# Each is a scara_drake.sim.scenario.Scenario in Drake's YAML; fields not given keep their
# defaults (controller hinf, noise_std 1e-5, seed 0, Ts 1 ms, the packaged URDF).
# Run one with: scara-drake simulate --scenario setpoint3 --out DIR

setpoint1:
  description: "paper test 1: constant hold: every joint starts off a fixed setpoint and converges to it"
  reference: setpoint1
setpoint2:
  description: "paper test 2: single step: hold, then one smooth 0.5 s step of every joint at t = 4 s"
  reference: setpoint2
setpoint3:
  description: "paper test 3: staircase: four 0.5 s steps every 2 s, the quill stepping up and down"
  reference: setpoint3
setpoint4:
  description: "paper test 4: sinusoid: one sine per joint (0.2-0.4 Hz) about a mid-range offset"
  reference: setpoint4
setpoint5:
  description: "paper test 5: multi-sine: three sines per joint between 0.1 and 1.1 Hz"
  reference: setpoint5
setpoint6:
  description: "paper test 6: abrupt changes: fast 0.3 s steps at irregular times, joints moving in opposite directions"
  reference: setpoint6
setpoint7:
  description: "paper test 7: pick and place: rest-to-rest quintics; lower, lift, swing, lower, lift, return"
  reference: setpoint7
setpoint8:
  description: "paper test 8: mix: a sine on the shoulder, steps on the elbow, a quill hold and a staircase on the wrist"
  reference: setpoint8

# The paper's disturbance test (Tables II, VII): the real m2 is 60 % heavier than the model.
setpoint3_m2_plus60:
  description: "setpoint3 with the real arm-2 mass x1.6 (the controller keeps the nominal model)"
  reference: setpoint3
  robot: {scale: {m2: 1.6}}
setpoint3_payload_2kg:
  description: "setpoint3 carrying a 2 kg payload the controller does not know"
  reference: setpoint3
  robot: {payload_kg: 2.0}
# The corners of the Monte Carlo region (scara-drake montecarlo).
heavy_corner:
  description: "setpoint3, 5 s: every mass x1.6, a 2 kg payload, friction x1.5"
  reference: setpoint3
  duration_s: 5.0
  robot: {payload_kg: 2.0, scale: {m1: 1.6, m2: 1.6, m3: 1.6, m4: 1.6, b1: 1.5, b2: 1.5, b3: 1.5, b4: 1.5}}
light_corner:
  description: "setpoint3, 5 s: every mass x0.4, no payload, friction x0.5"
  reference: setpoint3
  duration_s: 5.0
  robot: {scale: {m1: 0.4, m2: 0.4, m3: 0.4, m4: 0.4, b1: 0.5, b2: 0.5, b3: 0.5, b4: 0.5}}
# The standard SCARA cycle of datasheets, planned in task space (scara-drake cycle).
# a pick-and-place cycle may carry a payload the controller does not know: its filter estimates
# the payload (a prior of 2 kg along d theta / d m) beside the disturbance forces, the other
# parameters nearly fixed (1 % prior, no garrote)
# The cycles run hinf at 50 rad/s (a stored fit of data/hinf_tuning.json): an unknown payload
# is first felt as the quill's sag in the first tens of ms, before the estimate has it, and the
# sag falls with the bandwidth. Measured (noise 1e-5): max tool error at 30 / 50 rad/s, payload
# 0 kg 0.095 / 0.066 mm, 1 kg 0.48 / 0.32, 2 kg 1.04 / 0.67, 3 kg 1.45 / 0.97; torque noise RMS
# u1..u3 [0.20, 0.091, 1.34] / [0.23, 0.10, 1.49] N m, N m, N; no torque at its limit.
cycle:
  description: "the standard cycle: up 25 mm, across 305 mm, down 25 mm, a 50 ms place dwell, and back (Toppra at 0.8 of the limits)"
  reference: {}
  controller: hinf
  controller_options: {bandwidth: 50.0}
  estimator: {disturbance: parameters+forces, payload_prior_kg: 2.0, parameter_prior: 0.01, parameter_walk: 1.0e-5, significance: 0.0}
cycle_payload_2kg:
  description: "the standard cycle carrying a 2 kg payload, declared to the planner, unknown to the controller"
  reference: {}
  robot: {payload_kg: 2.0}
  controller: hinf
  controller_options: {bandwidth: 50.0}
  estimator: {disturbance: parameters+forces, payload_prior_kg: 2.0, parameter_prior: 0.01, parameter_walk: 1.0e-5, significance: 0.0}
# The robustness cases (scara-drake robustness): what no model of the package contains.
robust_nominal:
  description: "robustness case: setpoint3, 5 s, nothing the model does not contain"
  reference: setpoint3
  duration_s: 5.0
robust_m2_plus5:
  description: "robustness case: arm 2 5 % heavier (in the regressor's class)"
  reference: setpoint3
  duration_s: 5.0
  robot: {scale: {m2: 1.05}}
robust_m2_plus10:
  description: "robustness case: arm 2 10 % heavier (in the regressor's class)"
  reference: setpoint3
  duration_s: 5.0
  robot: {scale: {m2: 1.10}}
robust_sine_joint1:
  description: "robustness case: an external 2 N m sine at 3 Hz on the shoulder"
  reference: setpoint3
  duration_s: 5.0
  disturbance: [{kind: sine, joint: 1, amplitude: 2.0, frequency_hz: 3.0}]
robust_sine_quill:
  description: "robustness case: an external 5 N sine at 3 Hz on the quill"
  reference: setpoint3
  duration_s: 5.0
  disturbance: [{kind: sine, joint: 3, amplitude: 5.0, frequency_hz: 3.0}]
robust_coulomb:
  description: "robustness case: Coulomb friction 2 N m, 1 N m, 5 N, 0.05 N m (ramp through v = 0 at 0.05 rad/s, m/s)"
  reference: setpoint3
  duration_s: 5.0
  robot: {coulomb: [2.0, 1.0, 5.0, 0.05]}
robust_pickup:
  description: "robustness case: a 2 kg part picked up at 2.5 s (8 s run; the error is measured over 7-8 s)"
  reference: setpoint3
  duration_s: 8.0
  robot: {payload_events: [{t_s: 2.5, payload_kg: 2.0}]}
robust_delay:
  description: "robustness case: the actuators apply the torque 1 ms late"
  reference: setpoint3
  duration_s: 5.0
  robot: {actuation_delay_s: 0.001}
robust_noise_underestimated:
  description: "robustness case: the sensor noise is 1e-4, the filter is told 1e-5 (R = 1e-10)"
  reference: setpoint3
  duration_s: 5.0
  noise_std: 1.0e-4
  estimator: {R: 1.0e-10}
robust_noise_overestimated:
  description: "robustness case: the sensor noise is 1e-6, the filter is told 1e-5 (R = 1e-10)"
  reference: setpoint3
  duration_s: 5.0
  noise_std: 1.0e-6
  estimator: {R: 1.0e-10}
robust_r_too_large:
  description: "robustness case: the filter's R is 100x the noise variance"
  reference: setpoint3
  duration_s: 5.0
  estimator: {R: 1.0e-8}
robust_r_too_small:
  description: "robustness case: the filter's R is 1/100 of the noise variance"
  reference: setpoint3
  duration_s: 5.0
  estimator: {R: 1.0e-12}
robust_bias:
  description: "robustness case: a 0.1 mm bias on the quill's encoder (not observable: the error equals it)"
  reference: setpoint3
  duration_s: 5.0
  sensor: {bias: [0.0, 0.0, 1.0e-4, 0.0]}
