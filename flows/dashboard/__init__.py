"""The operators' dashboard (``hostpg dashboard``) and the static batch report (``hostpg report``).

Read-only views of the batch records, the manifest and the asset runs: see ``app`` for the
server and its routes, ``data`` for what is read, ``render`` for the HTML, ``report`` for the
single-file report.
"""

from flows.dashboard.app import Dashboard, DashboardServer, make_app, make_server, serve
from flows.dashboard.data import NotFound
from flows.dashboard.report import render_report, write_report

__all__ = ["Dashboard", "DashboardServer", "NotFound", "make_app", "make_server", "serve", "render_report",
           "write_report"]
