name: obstacles
description: >
  Paper §4.2 (Fig. 14-17, 21, Table 1): a cooperative wedge drives 2.5 m along +x. A cylinder stands on
  each follower's lane (y = ±0.40 m, the lanes are at ±0.354 m) and none on the leader's (0.26 m of
  clearance, beyond the 0.2 m IR range), so each follower must avoid its own obstacle with its IR
  sensors while the leader slows down for them.
arena: {width: 4.0, height: 3.0}
robots:
  - {name: leader, role: leader, x: -1.3, y: 0.0, theta: 0.0}
  - {name: follower_1, role: follower, x: -1.75, y: 0.55, theta: 0.0}
  - {name: follower_2, role: follower, x: -1.8, y: -0.5, theta: 0.0}
formation: {shape: wedge, spacing: 0.5, cooperative: true}
controllers:
  leader: {type: villela, k_f: 2.0}
  # Followers stop 5 mm from their slot, not the default 20 mm: with eq. 6 a cooperative leader stalls
  # wherever K_p·d_l < K_f·d_s, so the followers' stop radii (summed, times K_f) must stay below K_p
  # times the leader's arrival tolerance, or the leader never arrives.
  follower: {type: villela, stop_radius: 0.005}
# The authors' additive avoidance layer (the default): the shipped DDPG follower was trained with it in
# the loop (see assets/policies/README.md). It still meets a limit cycle with it at obstacle_1: from
# 17 s to 28 s (cooperative) follower_1 pivots away from the cylinder (the layer) and back to its slot
# behind it (the policy) without driving forward, and then gets round (the README's Table 1 notes).
target: {x: 1.2, y: 0.0}
obstacles:
  - {kind: cylinder, name: obstacle_1, x: -0.3, y: 0.40, radius: 0.07}
  - {kind: cylinder, name: obstacle_2, x: 0.1, y: -0.40, radius: 0.07}
duration: 90.0
seed: 0
# The shield (SafetyConfig): the forward speed bounded so that no IR-seen gap closes below 2.5 cm;
# it acts only within a few centimetres of contact (this scenario's runs are unchanged by it).
safety: {enabled: true}
