# @package perturb.none
# No perturbation (the empty preset: combines with anything to nothing).
