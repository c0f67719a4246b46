"""State estimation for Krang on the Kane model of the wheeled inverted pendulum.

``estimator.model`` holds the numeric model (no sympy at run time), ``estimator.derivation``
the symbolic derivation by Kane's method it is checked against, ``estimator.ekf`` the EKF and
its tuning, ``estimator.readings`` the sensor samples it reads. It imports nothing of the bus
(``krang_hw``), the simulated world (``krang_hw.sim``) or replay.
"""
