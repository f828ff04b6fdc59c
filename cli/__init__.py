"""graspbag's command line (installed as ``graspbag.cli``)."""
