"""Headless runs and what they write: scenario runs with overrides (``runs``), the trajectory recorder,
metrics, seeded random layouts, the evaluation suite, robustness, the suite on Ray tasks
(``distributed``), the paper's report, figures and Markdown tables."""
