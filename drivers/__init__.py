"""Device drivers: one small interface per device kind, each with a real driver."""
