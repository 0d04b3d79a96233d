name: formation
description: >
  Paper §4.1 (Fig. 7-13): a leader and two followers that start out of formation, the followers behind
  and to each side, all heading +x. The leader drives 1.1 m to the target. Run it with cooperation off
  (the leader does not wait; the wedge breaks and re-forms at the target) and on (the leader slows down
  for the followers by eq. 6; the run takes longer and the wedge holds).
arena: {width: 4.0, height: 3.0}
robots:
  - {name: leader, role: leader, x: -0.8, y: 0.0, theta: 0.0}
  - {name: follower_1, role: follower, x: -1.3, y: 0.5, theta: 2.6}
  - {name: follower_2, role: follower, x: -1.2, y: -0.25, theta: -2.2}
formation: {shape: wedge, spacing: 0.5, cooperative: false}
controllers:
  leader: {type: villela, k_f: 2.0}
  # Followers stop 5 mm from their slot, not the default 20 mm: with eq. 6 a cooperative leader stalls
  # wherever K_p·d_l < K_f·d_s, so the followers' stop radii (summed, times K_f) must stay below K_p
  # times the leader's arrival tolerance, or the leader never arrives.
  follower: {type: villela, stop_radius: 0.005}
target: {x: 0.3, y: 0.0}
duration: 60.0
seed: 0
# The shield (SafetyConfig): the forward speed bounded so that no IR-seen gap closes below 2.5 cm;
# it acts only within a few centimetres of contact (this scenario's runs are unchanged by it).
safety: {enabled: true}
