"""Stage 5, evaluate: the claim against the reconstruction, patch by patch
(``stage.run_evaluation``), its metrics as pure array functions (``metrics``) and the report
(``report``)."""
