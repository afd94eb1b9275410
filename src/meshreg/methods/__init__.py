"""Registration methods. Each exposes ``register(template, target, ...) -> Registration``-ready arrays."""
