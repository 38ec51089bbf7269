"""Colour segmentation of instrument markers (pure): used by the segmenter service, the web
gateway's JPEG fallback, offline tracking and the benchmarks."""
