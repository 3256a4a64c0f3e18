"""Evaluation: scenarios, comparators, the report (``mfrpinp eval``) and benchmarks."""
