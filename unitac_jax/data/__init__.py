"""Datasets: the episode layout, contact labels → T-CoT text, MCAP episode files, normalisation statistics."""
