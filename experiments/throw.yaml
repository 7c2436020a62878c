# The quickstart experiment until the robot environments land: for which
# launch angles and speeds does a throw land on a target 10 m away?
# The simulator is an external program (experiments/command_example.py) that
# speaks the `command` protocol (docs/command_simulator.md). Every distance has
# two angles (a flat and a lofted throw, theta and pi/2 - theta), so the
# certificate q(angle, speed | r*) is bimodal and curved.
name: throw
seed: 1
parameters:
  - {name: angle, low: 0.05, high: 1.5}    # rad above the ground
  - {name: speed, low: 1.0, high: 15.0}    # m/s
simulator:
  type: command
  command: {argv: [command_example.py, --target, "10"], timeout_s: 60, outputs: 1}
inference:
  rounds: 5
  simulations_per_round: 500
  condition: {rule: max_reward}
  training: {max_epochs: 300}
  # MAF, the paper's estimator (Sec. 3), which results/ reproduces; a spec
  # that names no type gets NSF (docs/estimators.md, "The default").
  flow: {type: maf}
output: {dir: runs}
