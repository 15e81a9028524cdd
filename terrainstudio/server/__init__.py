"""FastAPI app, routes, websocket, auth."""
