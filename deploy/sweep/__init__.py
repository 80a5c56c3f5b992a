"""``pbrl sweep``: main.py the commands (``pbrl sweep``, ``pbrl sweep report``) and what they do;
grammar.py the sweep file and its planned runs; runner.py the sweep folder and the runs' launches;
report.py the statistics over seeds, the table and the plots."""
