# The packaged scenarios of scara_drake (scara-drake scenarios lists them).
# Each is a scara_drake.scenario.Scenario in Drake's YAML; fields not given keep their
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
cycle:
  description: "the standard cycle: up 25 mm, across 305 mm, down 25 mm, a 50 ms place dwell, and back (Toppra at 0.8 of the limits)"
  reference: {}
cycle_payload_2kg:
  description: "the standard cycle carrying a 2 kg payload, declared to the planner, unknown to the controller"
  reference: {}
  robot: {payload_kg: 2.0}
