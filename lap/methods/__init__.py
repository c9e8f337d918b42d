"""The methods lap trains and compares: one module per method (what it is) and the registry that names them.

Nothing is imported here, so that lap.language_action and the data layer can import one method's target
format (lap.methods.pi05_fast.FastTokens) without the registry; consumers ask lap.methods.registry.
"""
