"""The machine a benchmark ran on, for its JSON: CPU model, core count, AMX, load average.

The benchmarks run as scripts (`python bench/X.py`), so this folder is on sys.path: `import machine`.
"""

import os
import platform


def _cpuinfo() -> dict[str, str]:
  """The first processor's fields of /proc/cpuinfo ({} where there is none)."""
  try:
    with open('/proc/cpuinfo') as f:
      block = f.read().split('\n\n', 1)[0]
  except OSError:
    return {}
  pairs = (line.split(':', 1) for line in block.splitlines() if ':' in line)
  return {k.strip(): v.strip() for k, v in pairs}


def describe() -> dict:
  """{cpu, cpu_count, amx_bf16 (bf16 matmuls on AMX, which XLA:CPU uses through YNNPACK), loadavg}."""
  info = _cpuinfo()
  return dict(cpu=info.get('model name') or platform.processor() or platform.machine(), cpu_count=os.cpu_count(),
              amx_bf16='amx_bf16' in info.get('flags', '').split(), loadavg=os.getloadavg())
