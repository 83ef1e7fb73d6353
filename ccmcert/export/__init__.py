"""The certified controller u(x) as a CasADi Function, C source or an ONNX model, checked."""
