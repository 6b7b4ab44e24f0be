"""Wire-level fakes: a Protocol 2.0 servo chain, an Allegro V4 on a virtual CAN bus, a XELA websocket server."""
