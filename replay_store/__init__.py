"""The replay store: persists episodes as MCAP files, keeps the SQLite index, serves episodes,
tags and checkpoint blobs over the bus (``autoil store``), plus ``autoil episodes`` tools."""
