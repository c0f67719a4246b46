"""The simulated world: the plant (Kane model, RK4, drive train, pushes), the sensor models,
the reference LQR and the scenario library. Not the estimator: it uses ``estimator``'s model
and parameters as physics, and the estimator never imports it. Knows nothing of the bus."""
