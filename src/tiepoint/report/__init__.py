"""The experiment report: one self-contained HTML page with its figures."""
