"""A toy experiment family that lives in tests/ only: a point on a plane, its trials, its evaluation
stage on the template (stages/evaluation.py) and its report. tests/test_toy_family.py runs it through
the engine end to end: adding a family needs no edit of hwm's core, the engine or the template."""
