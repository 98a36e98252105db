"""Anatomy: vertebral levels, TotalSegmentator label maps, morphometry, phantoms."""
