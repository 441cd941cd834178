"""What the data say about the parameters: information, covariance, consider term, identifiability."""
