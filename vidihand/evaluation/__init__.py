"""Evaluation: the coverage-aware protocol for one method (`metrics`), the comparison of several
(`comparison`), the Markdown/PNG report (`report`) and the paper's published figures (`published`).
"""
