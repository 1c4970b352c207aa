"""Importers: convert recordings from other tools into the suite's log format (v1).

One module per source format, each exposing ``read_*`` functions that build a
:class:`~bench.importers.common.Source`; :func:`~bench.importers.common.convert` writes it.
``bench import FORMAT SRC DST`` (``bench.cli.import_cmd``) is the command-line front.
"""
