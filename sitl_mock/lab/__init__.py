"""Experiments: the lockstep harness, campaigns, results, benches and the demo (the only part that imports companion)."""
