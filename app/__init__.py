"""The browser lab: a viser server that renders a running Simulation and turns clicks into commands."""
