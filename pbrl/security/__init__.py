"""Who may do what: the run CA and per-role certificates, and the router's access-control table."""
