"""The run's log: the recorder (the MCAP writer), the reader and recovery, replay and the report."""
