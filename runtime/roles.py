"""Operator roles: who may ask the runtime for what (one table, read by teleop, its ACL and credentials).

A client's role is the common name of its certificate, or that name's prefix before the first ``-``
(``operator-alice`` is an operator). ``estop`` is a pendant: it may stop the robot and read status only.
"""
from __future__ import annotations

ROLE_OPS: dict[str, frozenset[str]] = {
    "operator": frozenset({"goal", "cancel", "stand", "walk", "damp", "estop", "reset", "status"}),
    "observer": frozenset({"status"}),
    "estop": frozenset({"estop", "status"}),
}
ROLES = tuple(ROLE_OPS)
ALL_OPS = frozenset().union(*ROLE_OPS.values())


def role_of(common_name: str) -> str:
    """The role a certificate's common name carries; ValueError when it names none."""
    role = common_name.split("-", 1)[0]
    if role not in ROLE_OPS:
        raise ValueError(f"common name {common_name!r} carries no role (it must be one of {', '.join(ROLES)}, "
                         "or start with one and a '-')")
    return role


def role_key(prefix: str, role: str) -> str:
    """The queryable a role's requests go to: each role its own, so zenoh's ACL can keep a role off the
    others' keys, and an e-stop never queues behind an operator's requests."""
    if role not in ROLE_OPS:
        raise ValueError(f"unknown role {role!r}")
    return f"{prefix}/teleop/{role}"


def acl_config(prefix: str, common_names: dict[str, list[str]]) -> dict:
    """zenoh access control for the runtime's teleop session, default deny: each role's certificate
    common names may query that role's key (and get its replies) and follow the status stream."""
    unknown = set(common_names) - set(ROLE_OPS)
    if unknown:
        raise ValueError(f"unknown roles {sorted(unknown)}; roles: {', '.join(ROLES)}")
    status = f"{prefix}/status"
    rules = [{"id": "status", "permission": "allow", "flows": ["ingress", "egress"],
              "messages": ["declare_subscriber", "put"], "key_exprs": [status]}]
    subjects, policies = [], []
    for role, names in common_names.items():
        if not names:
            continue
        for cn in names:
            if role_of(cn) != role:
                raise ValueError(f"common name {cn!r} listed for role {role} carries role {role_of(cn)}")
        rules.append({"id": f"teleop-{role}", "permission": "allow", "flows": ["ingress", "egress"],
                      "messages": ["query", "reply", "declare_queryable"], "key_exprs": [role_key(prefix, role)]})
        subjects.append({"id": role, "cert_common_names": list(names)})
        policies.append({"rules": ["status", f"teleop-{role}"], "subjects": [role]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}
