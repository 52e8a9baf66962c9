"""The store: the tables (models), the engine and sessions (db), the settings and the schema
migrations. The bottom layer: it imports no other project package (docs/architecture.md)."""
