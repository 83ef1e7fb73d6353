"""The validated system, the controller, the metric kinds and the frozen closed loop."""
