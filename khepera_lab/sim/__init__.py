"""The world and its loop: the Chipmunk door, sensors, the pymunk world, formation errors, the cooperative
leader's wait guard, rewards, faults, commands, interaction rules, the Frame, :class:`Simulation` and
:class:`Runner`. Headless and light: importing it pulls in neither gymnasium, torch, matplotlib nor ray."""
