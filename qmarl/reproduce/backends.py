"""Where the reproduction's tasks run: a local process pool or Ray; results depend only on seeds."""

from __future__ import annotations

from concurrent.futures import ProcessPoolExecutor

from qmarl.errors import QmarlError


class LocalBackend:
    """A pool of ``workers`` spawned processes on this machine."""

    def __init__(self, workers: int):
        import multiprocessing as mp

        self.pool = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"))

    def map(self, fn, calls: list[tuple]) -> list:
        futures = [self.pool.submit(fn, *args) for args in calls]
        return [f.result() for f in futures]

    def close(self):
        self.pool.shutdown(wait=True, cancel_futures=True)


class RayBackend:
    """Ray tasks, one per run; a local Ray instance (its files in the user's temp dir, removed
    afterwards: Unix socket paths must stay short) unless ``address`` names a cluster."""

    def __init__(self, workers: int, address: str | None):
        try:
            import ray
        except ImportError:
            raise QmarlError(
                "the ray backend needs Ray: pip install 'qmarl-factory[distributed]'"
            ) from None
        import tempfile

        self.ray, self.temp_dir = ray, None
        if address:
            ray.init(address=address, ignore_reinit_error=True, log_to_driver=False)
        else:
            self.temp_dir = tempfile.mkdtemp(prefix="qmarl-ray-")
            ray.init(
                num_cpus=workers,
                include_dashboard=False,
                ignore_reinit_error=True,
                log_to_driver=False,
                _temp_dir=self.temp_dir,
            )

    def map(self, fn, calls: list[tuple]) -> list:
        remote = self.ray.remote(num_cpus=1)(fn)
        return self.ray.get([remote.remote(*args) for args in calls])

    def close(self):
        import shutil

        self.ray.shutdown()
        if self.temp_dir:
            shutil.rmtree(self.temp_dir, ignore_errors=True)


def make_backend(name: str, workers: int, ray_address: str | None = None):
    """The backend ``name`` ('local' or 'ray') with ``workers`` parallel tasks."""
    if name == "ray":
        return RayBackend(workers, ray_address)
    if name == "local":
        return LocalBackend(workers)
    raise QmarlError(f"unknown backend {name!r}; choose local or ray")
