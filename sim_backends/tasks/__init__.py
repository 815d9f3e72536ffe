"""Tasks of the pybullet-only rigs (the peg insertion and the snake head-lift): reward, failure and
action map of each, defined beside the simulators they score (the daemon's own tasks are in
:mod:`hil.core.tasks`)."""
