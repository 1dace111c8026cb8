"""Where a checkpoint's weights came from, as `rtvla-edge info` prints it (from the metadata an import
writes: source format, file hashes, what was imported, kept and seeded)."""

from __future__ import annotations


def provenance_lines(metadata: dict) -> list[str]:
    records = [*metadata.get("import_history", []), metadata["import"]]
    lines = ["provenance:"]
    for step, record in enumerate(records, 1):
        lines.append(f"  import {step}: {', '.join(record['imported'])} from {record['source_format']} "
                     f"{record['source']} (architecture: {record['architecture_from']})")
        lines += [f"    sha256 {digest}  {name}" for name, digest in record["files"].items()]
        lines.append(f"    tensors: {record['tensors_used']} used, {len(record['tensors_dropped'])} dropped"
                     + "".join(f"; widened {n} {dtype}" for dtype, n in record["widened_to_fp32"].items()))
        if record.get("kept_from_into"):
            lines.append(f"    kept from --into: {', '.join(record['kept_from_into'])}")
    last = records[-1]
    seeded = last["seeded"]
    lines.append(f"  seeded (random, untrained): {', '.join(seeded) if seeded else 'nothing'}"
                 + (f" (seed {last['seed']})" if seeded and last.get("seed") is not None else ""))
    if last["partly_initialised"]:
        lines.append("  partly initialised: only the imported parts hold trained weights")
    return lines
