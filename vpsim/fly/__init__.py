"""Stage 3, fly: the tour (``tour``: plan.json read for flying, the obstacle map of
``vpsim.scene.airspace``, the route of ``route``; ``route_figure`` draws it), the controller
and the wind, the flight session (``session``), the PyBullet simulation (``sim``, the only
place that imports PyBullet) and the flight (``stage.run_flight``)."""
