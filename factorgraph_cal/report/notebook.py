"""Run the certification notebook (reports/certification.ipynb) for a results folder, papermill-style."""

from __future__ import annotations

from pathlib import Path

TEMPLATE = Path(__file__).resolve().parents[2] / "reports" / "certification.ipynb"
PACKAGES = ("nbformat", "nbclient", "jupyter_client", "ipykernel")
"""What running the notebook needs (the 'notebook' extra of pyproject.toml)."""
INSTALL = "pip install 'factorgraph-cal[notebook]'"


class NotebookUnavailable(RuntimeError):
    """The notebook packages are not installed: which, and what to install."""


def check_packages() -> None:
    """NotebookUnavailable naming the PACKAGES that cannot be imported, if any (before any work).
    ipykernel is only looked for: the kernel's own process imports it."""
    import importlib
    import importlib.util

    missing = []
    for name in PACKAGES:
        try:
            if name == "ipykernel":
                if importlib.util.find_spec(name) is None:
                    missing.append(name)
            else:
                importlib.import_module(name)
        except ImportError:
            missing.append(name)
    if missing:
        raise NotebookUnavailable(
            f"the notebook needs {', '.join(PACKAGES)}; not installed: {', '.join(missing)} ({INSTALL})"
        )


def inject_parameters(nb, **parameters):
    """A copy of ``nb`` with a cell setting ``parameters`` after the cell tagged 'parameters'."""
    import copy

    import nbformat

    nb = copy.deepcopy(nb)
    index = next(
        (i for i, c in enumerate(nb.cells) if "parameters" in c.get("metadata", {}).get("tags", [])), -1
    )
    cell = nbformat.v4.new_code_cell("\n".join(f"{k} = {v!r}" for k, v in parameters.items()))
    cell.metadata["tags"] = ["injected-parameters"]
    nb.cells.insert(index + 1, cell)
    return nb


def run_certification_notebook(
    results_dir, trials: int = 100, jobs: int = 1, template: Path = TEMPLATE, reuse_certificate: bool = False
) -> Path:
    """Execute the notebook for ``results_dir`` and write it there as certification.ipynb.
    ``reuse_certificate``: the notebook shows the certificate.json already in the folder (written by
    `certify` with the same trials) instead of running the Monte Carlo again."""
    check_packages()
    import tempfile

    import nbformat
    from jupyter_client import KernelManager
    from nbclient import NotebookClient

    from ..files.io import atomic_write

    results_dir = Path(results_dir).resolve()
    nb = inject_parameters(
        nbformat.read(template, as_version=4),
        results_dir=str(results_dir),
        trials=trials,
        jobs=jobs,
        reuse_certificate=reuse_certificate,
    )
    # the kernel talks to us over Unix sockets in a private folder: local only, and without the kernel's
    # warning about unencrypted TCP
    with tempfile.TemporaryDirectory(prefix="factorgraph-cal-kernel-") as sockets:
        km = KernelManager(kernel_name="python3", transport="ipc", ip=str(Path(sockets) / "kernel"))
        try:
            NotebookClient(
                nb, km=km, timeout=1800, resources={"metadata": {"path": str(results_dir)}}
            ).execute()
        finally:  # a kernel manager we pass in is ours to shut down
            if km.has_kernel:
                km.shutdown_kernel()
    return atomic_write(results_dir / "certification.ipynb", nbformat.writes(nb))
