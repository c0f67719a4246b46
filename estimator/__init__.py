"""State estimation for Krang on the Kane model of the wheeled inverted pendulum.

``estimator.model`` holds the numeric model (no sympy at run time), ``estimator.derivation``
the symbolic derivation by Kane's method it is checked against, ``estimator.plant`` the
plant simulator with sensor models and the reference LQR.
"""
