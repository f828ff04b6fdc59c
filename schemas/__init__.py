"""JSON Schemas of graspbag's own messages (installed as ``graspbag.schemas``)."""
