"""Stage 2, plan: the sampling space and directions, visibility, the cover, the view graph,
and the planner that writes plan.json (``stage.run_plan``)."""
