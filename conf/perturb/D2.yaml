# @package perturb.D2
# The paper's D2: tire-road friction halved from the start.
kind: friction
scale: 0.5
