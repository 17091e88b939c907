"""Stage 2, plan: the sampling space and directions, the flyable candidates (``flyable``),
visibility, the multi-cover (the problem, the triangulation pair rule, the greedy, local search
and the ILP), the view graph, and the planner that writes plan.json (``stage.run_plan``)."""
