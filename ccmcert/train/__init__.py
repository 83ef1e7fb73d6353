"""Training: co-train the controller and the metric with the verifier in the loop; certify()."""
