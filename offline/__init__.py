"""The offline tools: imports of the field's data, labeling a log, the reward refit, offline
policies and their comparison. They may import the roles; no role imports this package."""
