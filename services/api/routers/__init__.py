"""One router module per resource; ``services.api.main`` composes them."""
