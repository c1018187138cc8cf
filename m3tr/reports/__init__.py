"""The report stage: the paper's tables, figures and HTML report from the study's outputs.

* :mod:`m3tr.reports.study`   — which model plays which table row; the study check.
* :mod:`m3tr.reports.tables`  — the claims summary and the six tables (Markdown, LaTeX).
* :mod:`m3tr.reports.labels`  — label features measured on the label and split outputs.
* :mod:`m3tr.reports.figures` — PR curves, training curves, the qualitative figure (PNG).
* :mod:`m3tr.reports.html`    — the self-contained ``reports/index.html``.
* :mod:`m3tr.reports.report`  — reading the stage outputs, writing everything, MLflow.
"""
