"""Datasets: official layouts, synthetic scenes, samples, augmentation, pipeline."""
