# The paper's task-selection experiment (docs/selection.md): for each parameter
# subset, one certificate per policy (the FetchBox experiment with its
# parameters replaced by the subset; run once into
# <output.dir>/certificates/<subset>/<policy> and reused when present), then
# `trials` beliefs: centre ~ N(centre_mean, centre_std^2) per dimension in unit
# space, clipped to [0, 1]; the true object ~ N(centre, width^2) truncated to
# the box; the selectors see only draws of that belief. Methods: logprob (the
# paper), success (calibrated), random, always_<policy>, oracle, and the
# reference belief_rollouts: per trial, each policy rolled out on `rollouts`
# belief draws, the better one chosen (the Bayes choice from the belief alone,
# the ceiling of any selector that does not see the object; 32k extra
# rollouts per subset, ~10 min on 2 cores).
#   ivpost select-experiment experiments/task_selection.yaml
name: task_selection
seed: 1
trials: 1000
belief: {centre_mean: 0.5, centre_std: 0.7, width: 0.1, samples: 1000, rollouts: 16}
# The certificates' flows live on the prior box (inference.flow.support: box):
# the belief centres pile up on the box's faces, where an unbounded flow's
# density, and so P(success | belief), comes out too low (docs/selection.md,
# "Calibration"; results/task_selection/unbounded/ is this experiment with
# unbounded flows).
policies:
  - {name: push, spec: experiments/fetchbox_push.yaml, set: [inference.flow.support=box]}
  - {name: pickplace, spec: experiments/fetchbox_pickplace.yaml, set: [inference.flow.support=box]}
subsets:
  - {name: s0, parameters: [x, y]}
  - {name: s0_mass, parameters: [x, y, mass]}
  - {name: s0_h, parameters: [x, y, half_height]}
  - {name: s0_mass_h, parameters: [x, y, mass, half_height]}
  # Not in the paper's figure: the two parameters on which the policies'
  # strengths cross (push wins on short pucks, pick-and-place on narrow ones;
  # docs/fetchbox.md), so that selection has something to choose between.
  - {name: s0_w_h, parameters: [x, y, radius, half_height]}
  - {name: all, parameters: [x, y, mass, radius, half_height, sliding_friction, torsional_friction, rolling_friction]}
output: {dir: results/task_selection}
