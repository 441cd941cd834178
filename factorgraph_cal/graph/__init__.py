"""The factor graph of a problem: variables, keys, the parameters' layout, the gauge, LM backends."""
