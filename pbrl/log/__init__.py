"""The run's log: the recorder (the MCAP writer), the reader and recovery, the queries and labels
read back (labels.py), replay and the report."""
