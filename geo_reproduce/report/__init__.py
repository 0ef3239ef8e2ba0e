"""`make reproduce`'s report: the paper's tables with its numbers beside ours, claim verdicts, figures.

    python -m geo_reproduce.report --runs artifacts/reproduce --tables artifacts --out artifacts/report
    python -m geo_reproduce.report --readme README.md      # README.md's results block (make results)

Modules: runs (reading run directories, naming their data and budget), paper (its numbers), tables,
verdicts, figures, render (REPORT.md and its CSVs), readme (README.md's results block from the committed runs).
"""
