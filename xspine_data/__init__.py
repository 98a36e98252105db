"""xspine_data: CT + TotalSegmentator masks -> versioned bi-plane X-ray datasets.

Import direction: ``xspine_data`` never imports ``xspine_model``.
"""

__version__ = "0.1.0"
