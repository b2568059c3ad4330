"""The built-in datasets of ``cml run``, one module each, registered on import
(:mod:`sensors.logs.registry`): Victoria Park, UTIAS MRCLAM, the laser logs (CARMEN, URG
rover), ROS bags and the UCI sonar ring."""
