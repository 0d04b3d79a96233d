# The README's example sweep: the follower's added distance term (-w·d, TaskConfig.distance_weight)
# at 0 (no distance term; the other shaped terms stay), 5 and 10 (the shipped policy's), three seeds
# each, on a short budget (12k steps against the shipped 40k).
# Run: khepera-lab sweep docs/sweeps/follower_distance_weight.yaml --out docs/sweeps/follower_distance_weight
name: follower_distance_weight
role: follower
steps: 12000
seeds: [0, 1, 2]
search: grid
parameters:
  task.distance_weight: [0.0, 5.0, 10.0]
fixed:
  task.validate_every: 4000
  task.validation_layouts: 2
evaluation:
  layouts: 10
  seed: 2025
  modes: [on]
rank_by: median_total_iae_ratio
eval_episodes: 20
