"""Stage 5, evaluate: the claim against the reconstruction, patch by patch, and the report
(``stage.run_evaluation``)."""
