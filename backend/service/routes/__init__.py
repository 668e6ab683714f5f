"""The service's routes, one module per concern, each adding its routes to `create_app`'s app with
`add_routes(app, state, guarded)`: health, generation, captions (and embeddings), libraries (and
search), sequence, path."""
