"""Stage 3, fly: the route (obstacle map, tour), the controller and the wind, the PyBullet
simulation (``sim``, the only place that imports PyBullet) and the flight (``stage.run_flight``)."""
