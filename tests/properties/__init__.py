"""Property-based tests (hypothesis) over every spline kind, order, batch shape and dtype."""
