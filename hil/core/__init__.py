"""The loop core: clock, fixed-rate loop, backend contract, filters, tasks, safety, rig assembly,
checkpoints and the session that runs one rig.

Imports hil.common, hil.config and the learners only; what it needs of telemetry and the service
manager it names as protocols (:mod:`hil.core.ports`). See docs/architecture.md, "Layers".
"""
