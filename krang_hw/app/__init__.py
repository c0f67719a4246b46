"""What joins the bus layer (``krang_hw``) and the estimator (``estimator``): the
configuration, the feed from protocol events to the EKF, the virtual Krang's wiring of the
simulated plant to the virtual devices, and the on-robot daemon with its zenoh and MCAP
layers. The only place that imports both; neither imports it."""
