"""A real local Ray cluster for the farm tests: a head and one more node process, both on loopback.

Ports are Ray's own choice (GCS and raylets bind port 0 and report what they got); the session folder is
a fresh short temporary directory (Ray's unix sockets live under it, and their names are length-limited),
so parallel suites never share a cluster, and `shutdown` stops every process Ray started for it."""

import os
import shutil
import tempfile
from pathlib import Path

# Ray turns a loopback address given to ray.init into the machine's network address, except where it treats the
# machine as a one-box "cluster" (its Windows/macOS default): with this set, every process of the test cluster
# and every driver the tests start stays on 127.0.0.1.
LOOPBACK_ENV = {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}
NODE_ARGS = {"num_cpus": 1, "node_ip_address": "127.0.0.1", "object_store_memory": 80 * 1024 * 1024}


class LocalCluster:
    def __init__(self):
        self.temp = tempfile.mkdtemp(prefix="ray-")
        self._old_env = {name: os.environ.get(name) for name in ("RAY_TMPDIR", *LOOPBACK_ENV)}
        os.environ["RAY_TMPDIR"] = self.temp  # where Ray keeps its session files and the address file
        os.environ.update(LOOPBACK_ENV)  # read once, when Ray is first imported
        from ray.cluster_utils import Cluster

        try:
            self.cluster = Cluster(initialize_head=True, head_node_args={**NODE_ARGS, "include_dashboard": False})
            self.cluster.add_node(**NODE_ARGS)
            self.cluster.wait_for_nodes()
        except BaseException:
            self.shutdown()
            raise
        self.address = self.cluster.address

    def raylet_pids(self) -> set[int]:
        nodes = [self.cluster.head_node, *self.cluster.worker_nodes]
        return {info.process.pid for node in nodes for info in node.all_processes.get("raylet", [])}

    def processes(self, title_prefix: str) -> dict[int, str]:
        """pid -> process title of this cluster's worker processes whose title starts with title_prefix."""
        raylets, found = self.raylet_pids(), {}
        for entry in Path("/proc").iterdir():
            if not entry.name.isdigit():
                continue
            try:
                title = (entry / "cmdline").read_bytes().split(b"\0")[0].decode(errors="replace")
            except OSError:
                continue
            if title.startswith(title_prefix) and _descends_from(int(entry.name), raylets):
                found[int(entry.name)] = title
        return found

    def env(self) -> dict:
        return {**os.environ, "RAY_TMPDIR": self.temp, **LOOPBACK_ENV}

    def shutdown(self):
        cluster = getattr(self, "cluster", None)
        if cluster is not None:
            cluster.shutdown()
        for name, value in self._old_env.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value
        shutil.rmtree(self.temp, ignore_errors=True)


def _descends_from(pid: int, ancestors: set[int]) -> bool:
    for _ in range(8):
        if pid in ancestors:
            return True
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            return False
        pid = int(fields[1])
        if pid <= 1:
            return False
    return False
