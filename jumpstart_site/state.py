"""The site's state: one zoo (through its :class:`~jumpstart_zoo.Registry`) and one store.

Everything derived from the manifest (the search index, the summary) is rebuilt when the
registry hands out a new manifest table, i.e. when the manifest file was replaced by a publish.
"""

from __future__ import annotations

import os
import threading
from pathlib import Path

import pyarrow as pa
from sqlalchemy import Engine
from sqlalchemy.orm import sessionmaker

from eval_harness.protocol import Protocol, load_protocol
from jumpstart_zoo.manifest.evaluations import EVALUATIONS_RELPATH
from jumpstart_zoo.registry.registry import Registry
from jumpstart_zoo.registry.roots import LocalRoot

from .search import SearchIndex
from .store import open_store
from .submissions.blobs import BlobStore
from .submissions.service import MODEL_MAX_BYTES
from .summary import BOOTSTRAP_REPS, ZooSummary

__all__ = ["Site"]


class Site:
    """A zoo and a store, with caches keyed on the manifest they were built from.

    Args:
        zoo: a zoo folder, ``hf://org/name`` or None (``$JUMPSTART_ZOO_HOME/zoo``).
        db_url: the store's SQLAlchemy URL (None: ``sqlite:///$JUMPSTART_ZOO_HOME/site.db``);
            migrated to the latest schema on start.
        bootstrap_reps: replicates of every confidence interval the pages show.
        data_dir: the site's data folder: submitted blobs and the workers' job folders (default
            ``$JUMPSTART_ZOO_HOME/site-data``).
        protocol: the official protocol submissions are verified under (a name under
            ``manifests/protocols/``, a file, or a Protocol; default ``jumpstart-study``).
        model_max_bytes: cap of a submitted ``model.safetensors`` (default 256 MiB).
    """

    def __init__(self, zoo: str | Path | None = None, db_url: str | None = None, *,
                 bootstrap_reps: int = BOOTSTRAP_REPS, data_dir: str | Path | None = None,
                 protocol: str | Path | Protocol | None = None, model_max_bytes: int | None = None):
        from jumpstart_zoo.paths import zoo_home

        from .store.engine import default_db_url

        self.bootstrap_reps = bootstrap_reps
        self.registry = Registry(zoo)
        self.db_url = db_url or default_db_url()
        self.engine: Engine = open_store(self.db_url)
        self.sessions = sessionmaker(self.engine, expire_on_commit=False)
        self.data_dir = Path(data_dir) if data_dir is not None else zoo_home() / "site-data"
        self.blobs = BlobStore(self.data_dir)
        self.model_max_bytes = model_max_bytes or MODEL_MAX_BYTES
        self.protocol: Protocol = (protocol if isinstance(protocol, Protocol)
                                   else load_protocol(protocol or "jumpstart-study"))
        self._lock = threading.Lock()
        self._index: SearchIndex | None = None
        self._summary: tuple[object, ZooSummary] | None = None
        self._table: object = None
        self._evaluations: tuple[object, pa.Table] | None = None

    @property
    def zoo_url(self) -> str:
        """Where the zoo is (folder or ``hf://`` name)."""
        return self.registry.url

    def index(self) -> SearchIndex:
        """The search index of the current manifest (rebuilt when the manifest changed)."""
        table = self.registry.manifest()
        with self._lock:
            if self._index is None or self._index.table is not table:
                self._index = SearchIndex(table)
            return self._index

    def _evaluations_key(self) -> tuple[int, int, int] | None:
        if not isinstance(self.registry.root, LocalRoot):
            return None
        try:
            st = os.stat(self.registry.root.path / EVALUATIONS_RELPATH)
        except FileNotFoundError:
            return None
        return (st.st_ino, st.st_mtime_ns, st.st_size)

    def evaluations(self) -> pa.Table:
        """The zoo's recorded evaluations (cached; re-read when the file changes)."""
        key = self._evaluations_key()
        with self._lock:
            if self._evaluations is not None and self._evaluations[0] == key:
                return self._evaluations[1]
        table = self.registry.evaluations()
        with self._lock:
            self._evaluations = (key, table)
        return table

    def summary(self) -> ZooSummary:
        """Counts and leaderboards of the current manifest and evaluations (cached)."""
        table = self.registry.manifest()
        key = (id(table), self._evaluations_key())
        with self._lock:
            if self._summary is not None and self._summary[0] == key and self._table is table:
                return self._summary[1]
        summary = ZooSummary(table, self.evaluations().num_rows, self.bootstrap_reps)
        with self._lock:
            self._summary, self._table = (key, summary), table
        return summary

    def warm(self, group: str = "action_space") -> None:
        """Build the index, the summary, the default leaderboard and its plot, the datasets' index.

        Run at start-up in a thread, so the first visitor does not wait for the bootstrap, and
        the first submission not for the imports of its shape check (torch, its optimizers'
        ``torch._dynamo``, the backends: about 10 s on a loaded 2-core machine).
        """
        _import_shape_check()
        self.index()
        summary = self.summary()
        summary.board(group)
        summary.plot_svg(group)
        summary.hub()

    def verified_results(self) -> int:
        """How many results this site's workers measured (tier ``verified``) are in the store."""
        from sqlalchemy import func, select

        from .store.models import Tier, VerifiedResult

        with self.engine.connect() as conn:
            return int(conn.scalar(select(func.count()).select_from(VerifiedResult)
                                   .where(VerifiedResult.tier == Tier.VERIFIED)) or 0)

    def close(self) -> None:
        """Release the store's connections."""
        self.engine.dispose()


def _import_shape_check() -> None:
    """Import what :func:`~jumpstart_site.submissions.service.validate` needs on first use."""
    import torch
    import torch._dynamo  # noqa: F401  (imported lazily by torch.optim, which the backends build)

    from jumpstart_zoo.backends import get_backend

    for name in ("d3rlpy", "chunked"):
        get_backend(name)
    torch.empty((1,), device="meta")
