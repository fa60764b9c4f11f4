"""A profile's stage overrides (pipeline.yaml `profiles:`), following `extends:`."""
from __future__ import annotations


def profile_overrides(profiles: dict[str, dict], name: str, err) -> dict[str, dict]:
    """{stage: its overrides} of a profile, those of the profile it `extends` first (a chain, no cycle)."""
    chain: list[str] = []
    while name in profiles and name not in chain:
        chain.append(name)
        base = profiles[name].get("extends")
        if base is not None and base not in profiles:
            raise err(("profiles", name, "extends"), f"profile {name!r} extends unknown profile {base!r}; "
                      f"profiles: {', '.join(sorted(profiles))}")
        name = base
    if name in chain:
        raise err(("profiles", chain[-1], "extends"), f"profiles {' -> '.join(chain + [name])} extend each other in a circle")
    merged: dict[str, dict] = {}
    for pname in reversed(chain):
        for sname, body in profiles[pname].items():
            if sname in ("description", "extends"):
                continue
            before = merged.get(sname, {})
            merged[sname] = {**before, **body, "params": {**before.get("params", {}), **body.get("params", {})}}
    return merged
