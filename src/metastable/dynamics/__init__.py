"""The hybrid model of the five-link biped and its step map (paper Section II)."""
