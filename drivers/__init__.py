"""Real transports behind hil's backend contract: CAN (python-can + cantools) and serial (pyserial).

Nothing is here yet: the analytic simulator in ``sim_backends`` is the only backend so far.
"""
