"""Controllers of both vehicles as pure step functions, and the pipeline the loop runs."""
