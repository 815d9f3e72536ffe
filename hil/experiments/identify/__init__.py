"""System identification: a rig's model from a recording of its ticks (``hil identify``)."""
