name: single
description: >
  One Khepera IV facing away from its target (paper §4.3.1, Fig. 18-20): the robot starts at the right,
  heading +x and slightly left, with the target 1.6 m to its left. It must turn around, which shows the
  shape of each controller's control surface. No obstacles, no formation.
arena: {width: 4.0, height: 3.0}
robots:
  - {name: robot, role: leader, x: 0.8, y: 0.2, theta: 0.5}
formation: {shape: wedge, spacing: 0.5, cooperative: false}
target: {x: -0.8, y: 0.0}
duration: 60.0
seed: 0
# The shield (SafetyConfig): the forward speed bounded so that no IR-seen gap closes below 2.5 cm;
# it acts only within a few centimetres of contact (this scenario's runs are unchanged by it).
safety: {enabled: true}
