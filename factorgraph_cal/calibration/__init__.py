"""The pipeline: problem, graph, LM, outliers, covariance, the Result, its validation and results.json."""
