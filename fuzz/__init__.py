"""Coverage-guided fuzzing of graspbag's parsers of untrusted bytes (``python -m fuzz TARGET``)."""
