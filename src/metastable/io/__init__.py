"""Files at the edges of the product: policy tables, walk recordings, checked paths, JSON."""
