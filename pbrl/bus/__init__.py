"""The bus and its messages: the zenoh session, the schemas and codec, the checks every received
message passes, the trajectory chunk reader, the topic keys, the router and port helpers."""
