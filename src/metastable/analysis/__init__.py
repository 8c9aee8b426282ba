"""From the step map to numbers: Monte Carlo, meshing, Markov chains, MFPT, policies, validation."""
