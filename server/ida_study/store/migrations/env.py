"""Alembic's environment for the study database (run by `ida_study.store.migrations`, never by hand).

The caller hands over an open connection in ``config.attributes["connection"]``; the alembic
command line works too (``alembic -x url=sqlite:///study.db ...`` with ``script_location`` set to
this folder), but ``ida-study db`` is the supported way.
"""

from alembic import context

from ida_study.store import models  # noqa: F401  (registers the tables on Base.metadata)
from ida_study.store.db import Base, make_engine

config = context.config


def run(connection) -> None:
    # render_as_batch: SQLite cannot ALTER a column's type; alembic's batch mode copies the table.
    context.configure(connection=connection, target_metadata=Base.metadata, render_as_batch=True,
                      compare_type=True)
    with context.begin_transaction():
        context.run_migrations()


connection = config.attributes.get("connection")
if connection is not None:
    run(connection)
else:
    url = context.get_x_argument(as_dictionary=True).get("url") or config.get_main_option("sqlalchemy.url")
    engine = make_engine(url)
    with engine.connect() as conn:
        run(conn)
    engine.dispose()
