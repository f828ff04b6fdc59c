"""Looking at results: evaluation against Cornell ground truth, comparing outputs, contact sheets,
viewer layouts."""
