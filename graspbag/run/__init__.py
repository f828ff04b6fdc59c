"""The run path of ``graspbag run``: the Detector, the reader and output stages, one sink per output
topic, the heatmap blend, cancellation."""
