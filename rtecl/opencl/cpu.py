"""The host CPU's identity: what a CPU OpenCL runtime compiles for, and what a record names."""

from __future__ import annotations

import dataclasses
import functools
import platform


@dataclasses.dataclass(frozen=True)
class HostCPU:
    """Vendor, family, model and marketing name, as the kernel reports them (``/proc/cpuinfo``
    on Linux; elsewhere what ``platform`` knows, family and model None)."""

    vendor: str
    family: int | None
    model: int | None
    name: str
    machine: str

    def short(self) -> str:
        """``AMD family 26 model 2 (AMD EPYC)``, or the name alone where family is unknown."""
        if self.family is None:
            return self.name or self.machine
        return f"{self.vendor} family {self.family} model {self.model} ({self.name})"

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def _vendor(vendor_id: str) -> str:
    return {"AuthenticAMD": "AMD", "GenuineIntel": "Intel"}.get(vendor_id, vendor_id)


@functools.cache
def host_cpu() -> HostCPU:
    """The CPU this process runs on (the first processor's entry)."""
    fields: dict[str, str] = {}
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if not line.strip():
                    break  # the first processor's block ends here
                key, _, value = line.partition(":")
                fields[key.strip()] = value.strip()
    except OSError:
        pass

    def number(key):
        try:
            return int(fields[key])
        except (KeyError, ValueError):
            return None

    name = fields.get("model name") or fields.get("Model") or platform.processor() or platform.machine()
    return HostCPU(_vendor(fields.get("vendor_id", "")), number("cpu family"), number("model"), name,
                   platform.machine())
