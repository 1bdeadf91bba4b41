"""Metrics: relations (Kümmerle), ATE/RPE, cloud metrics, feature residuals, segment lengths."""
