"""The human labeling page: ``pbrl labeler --teacher human --port 8000``.

security.py: the page's TLS, its token and the token's 0600 file, the Host and token checks;
annotators.py: the annotators and the queries rendered for them (the supplier thread);
routes.py: one function per method and path (the HTTP API); server.py: the HTTP server that
dispatches to them, and the labeler's page loop (serve).
"""
