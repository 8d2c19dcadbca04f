"""aec_dist: distributed, asynchronous Active Efficient Coding for a binocular robot head."""

__version__ = "0.1.0"
