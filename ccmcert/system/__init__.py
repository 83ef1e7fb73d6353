"""The system file read exactly: expressions, their evaluators, exact constants, the plant."""
