name: follower_distance_weight
role: follower
steps: 12000
seeds:
- 0
- 1
- 2
search: grid
samples: 1
search_seed: 0
parameters:
  task.distance_weight:
  - 0.0
  - 5.0
  - 10.0
fixed:
  task.validate_every: 4000
  task.validation_layouts: 2
evaluation:
  layouts: 10
  seed: 2025
  modes:
  - 'on'
rank_by: median_total_iae_ratio
rank_mode: 'on'
eval_episodes: 20
cpus_per_trial: 1.0
