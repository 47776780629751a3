"""Zenoh security for rfidnav hosts: TLS between hosts, mutual authentication, access control.

Every host's launcher runs one zenoh router. Its own services reach it over loopback; every
other host reaches it over TLS with mutual authentication, each host presenting a certificate
whose common name is its id (an RSU id, a vehicle id, or ``backoffice``), issued by the
deployment's CA. The router's access-control rules come from the topic table and the site:

- this host's own services (the loopback interface): every topic of the table, the simulator's
  only in the sim profile;
- a vehicle (certificate CN = its vehicle id): it may publish only under its own vehicle keys
  (odometry, V2X velocity, bumper reads and commands, lane position, tag-memory writes) and its
  own health, journal and liveliness; it receives the tracks and its own keys;
- an RSU (CN = an RSU id of the site): its own RSU keys, tracks, velocity decoded from tag
  memory, its own health, journal and liveliness; it receives everything but simulator topics;
- the back office (CN ``backoffice``): receives everything, publishes only its own health.

Anything else, and any host without a certificate from the CA, is refused: the default
permission is deny. ``rfidnav security test-ca`` makes a CA and host certificates for tests and
trials; real deployments issue theirs from their own PKI (see the README).
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path
from typing import Any

import zenoh

from rfidnav import router
from rfidnav.schemas.topics import LIVELINESS_TEMPLATE, ROOT, TOPICS, VERSION, topic
from rfidnav.services.common.config import LoadedProfile

BACKOFFICE = "backoffice"
VEHICLE_TOPICS = (
    "odometry",
    "velocity",
    "bumper_tag_read",
    "read_command",
    "read_attempt",
    "lane_position",
    "tag_memory_write",
)
RSU_TOPICS = ("rsu_tag_read", "rsu_velocity", "range", "track", "location_fix", "scene", "frame_transform")
PUBLISH = ["put", "delete", "liveliness_token", "declare_queryable", "reply"]
# Declaring interest is allowed anywhere in the site (the recorder subscribes to all of it, a back
# office to every track); what is then delivered is limited key by key by each subject's "receive"
DECLARE = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query", "query"]
RECEIVE = ["put", "delete", "reply", "liveliness_token"]


class SecurityError(ValueError):
    pass


def host_files(certs: Path, host: str) -> tuple[Path, Path, Path]:
    """(CA certificate, this host's certificate, its private key) in a certificates directory."""
    paths = (certs / "ca.pem", certs / f"{host}.pem", certs / f"{host}.key")
    missing = [str(p) for p in paths if not p.exists()]
    if missing:
        raise SecurityError(f"missing certificate files: {', '.join(missing)} (see `rfidnav security test-ca`)")
    return paths


def _alive(site: str, instance: str = "*") -> str:
    return LIVELINESS_TEMPLATE.format(site=site, service="*", instance=instance)


def _own_keys(site: str, instance: str) -> list[str]:
    """A host's own health, journal and liveliness keys (its services run as its instance)."""
    return [
        topic("health").selector(site=site, instance=instance),
        topic("input_journal").selector(site=site, instance=instance),
        _alive(site, instance),
    ]


def access_control(profile: LoadedProfile, instance: str) -> dict[str, Any]:
    site = profile.site.site_id
    sim_allowed = "sim" in profile.profile.services
    local = [
        t.selector(site=site)
        for t in TOPICS
        if sim_allowed or not t.key_template.startswith(f"{ROOT}/{VERSION}/{{site}}/sim/")
    ]
    local.append(_alive(site))
    rules: list[dict[str, Any]] = [
        _rule("declare", DECLARE, ["ingress", "egress"], [f"{ROOT}/{VERSION}/{site}/**"]),
        _rule("local", PUBLISH + RECEIVE, ["ingress", "egress"], local),
    ]
    subjects: list[dict[str, Any]] = [{"id": "local", "interfaces": ["lo"]}]
    policies: list[dict[str, Any]] = [{"rules": ["declare", "local"], "subjects": ["local"]}]
    everything_real = [k for k in local if "/sim/" not in k]
    tracks = [topic(t).selector(site=site) for t in ("track", "location_fix")]
    vehicles = sorted(profile.fleet())
    for vehicle in vehicles:
        own = [topic(t).selector(site=site, vehicle=vehicle) for t in VEHICLE_TOPICS]
        own = [k for k in own if not k.endswith("/velocity/*")] + [
            topic("velocity").selector(site=site, vehicle=vehicle, source="v2x")
        ]
        rules.append(_rule(f"{vehicle}-publish", PUBLISH, ["ingress"], own + _own_keys(site, vehicle)))
        rules.append(_rule(f"{vehicle}-receive", RECEIVE, ["egress"], tracks + own + _own_keys(site, vehicle)))
        subjects.append({"id": f"vehicle-{vehicle}", "cert_common_names": [vehicle]})
        policies.append(
            {"rules": ["declare", f"{vehicle}-publish", f"{vehicle}-receive"], "subjects": [f"vehicle-{vehicle}"]}
        )
    for rsu in profile.site.rsus:
        own = [topic(t).selector(site=site, rsu=rsu.rsu_id) for t in RSU_TOPICS]
        rules.append(_rule(f"{rsu.rsu_id}-publish", PUBLISH, ["ingress"], own + _own_keys(site, rsu.rsu_id)))
        rules.append(_rule(f"{rsu.rsu_id}-receive", RECEIVE, ["egress"], everything_real))
        subjects.append({"id": f"rsu-{rsu.rsu_id}", "cert_common_names": [rsu.rsu_id]})
        policies.append(
            {"rules": ["declare", f"{rsu.rsu_id}-publish", f"{rsu.rsu_id}-receive"], "subjects": [f"rsu-{rsu.rsu_id}"]}
        )
    rules.append(_rule("backoffice-publish", PUBLISH, ["ingress"], _own_keys(site, BACKOFFICE)))
    rules.append(_rule("backoffice-receive", RECEIVE, ["egress"], everything_real))
    subjects.append({"id": "backoffice", "cert_common_names": [BACKOFFICE]})
    policies.append({"rules": ["declare", "backoffice-publish", "backoffice-receive"], "subjects": ["backoffice"]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def _rule(rule_id: str, messages: list[str], flows: list[str], key_exprs: list[str]) -> dict[str, Any]:
    return {
        "id": rule_id,
        "messages": sorted(set(messages)),
        "flows": flows,
        "permission": "allow",
        "key_exprs": sorted(set(key_exprs)),
    }


def tls_section(certs: Path, host: str) -> dict[str, Any]:
    ca, cert, key = host_files(certs, host)
    return {
        "root_ca_certificate": str(ca),
        "listen_certificate": str(cert),
        "listen_private_key": str(key),
        "connect_certificate": str(cert),
        "connect_private_key": str(key),
        "enable_mtls": True,
        "verify_name_on_connect": True,
        "close_link_on_expiration": True,
    }


def router_settings(profile: LoadedProfile, certs: Path, instance: str) -> dict[str, Any]:
    """The zenoh config sections a secure host's router adds: TLS with mutual authentication on
    every link to another host, and the access-control rules above."""
    return {
        "transport/link/tls": tls_section(certs, instance),
        "access_control": access_control(profile, instance),
    }


def secure_endpoints(endpoints: list[str]) -> list[str]:
    """Every endpoint to another host over TLS (``tcp/...`` becomes ``tls/...``); loopback stays."""
    out = []
    for endpoint in endpoints:
        proto, _, address = endpoint.partition("/")
        local = address.startswith(("127.", "localhost", "[::1]"))
        out.append(endpoint if local or proto != "tcp" else f"tls/{address}")
    return out


def host_ids(profile: LoadedProfile, instance: str) -> list[str]:
    """Every host a site's deployment has: this one, its RSUs, its vehicles, the back office."""
    ids = [instance, *(r.rsu_id for r in profile.site.rsus), *sorted(profile.fleet()), BACKOFFICE]
    return list(dict.fromkeys(ids))


def make_test_ca(
    out: Path, hosts: list[str], addresses: dict[str, list[str]] | None = None, days: int = 30
) -> list[Path]:
    """A throw-away CA and one certificate per host (CN and DNS name = the host id, plus
    localhost, 127.0.0.1 and the host's ``addresses``: the names or IPs other hosts connect to,
    which TLS checks), EC P-256, with the openssl command line. For tests and trials only:
    private keys are written unencrypted, mode 600."""
    out.mkdir(parents=True, exist_ok=True)

    def openssl(*args: str) -> None:
        done = subprocess.run(["openssl", *args], capture_output=True, text=True)
        if done.returncode != 0:
            raise SecurityError(f"openssl {args[0]} failed: {done.stderr.strip()[:300]}")

    ec = ("-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes")
    if not (out / "ca.pem").exists():
        openssl("req", "-x509", *ec, "-keyout", str(out / "ca.key"), "-out", str(out / "ca.pem"),
                "-days", str(days), "-subj", "/CN=rfidnav test CA")  # fmt: skip
    written = [out / "ca.pem"]
    for host in hosts:
        if not host or any(c in host for c in "/ ,"):
            raise SecurityError(f"not a host id: {host!r}")
        ext = out / f"{host}.ext"
        names = [f"DNS:{host}", "DNS:localhost", "IP:127.0.0.1"] + [
            f"IP:{a}" if a.replace(".", "").isdigit() or ":" in a else f"DNS:{a}"
            for a in (addresses or {}).get(host, [])
        ]
        ext.write_text(
            f"subjectAltName={','.join(names)}\nextendedKeyUsage=serverAuth,clientAuth\nbasicConstraints=CA:FALSE\n"
        )
        openssl(
            "req", *ec, "-keyout", str(out / f"{host}.key"), "-out", str(out / f"{host}.csr"), "-subj", f"/CN={host}"
        )
        openssl("x509", "-req", "-in", str(out / f"{host}.csr"), "-CA", str(out / "ca.pem"), "-CAkey",
                str(out / "ca.key"), "-CAcreateserial", "-out", str(out / f"{host}.pem"), "-days", str(days),
                "-extfile", str(ext))  # fmt: skip
        for leftover in (ext, out / f"{host}.csr"):
            leftover.unlink()
        written.append(out / f"{host}.pem")
    for key in out.glob("*.key"):
        key.chmod(0o600)
    return written


def secure_router(
    profile: LoadedProfile, certs: Path, instance: str, listen: list[str], connect: list[str], config_file: str | None
) -> zenoh.Config:
    """The launcher's router config on a secure host: TLS to other hosts, loopback for its own
    services, mutual authentication and access control (``config_file``: a zenoh config to
    start from, e.g. with a deployment's own extra settings)."""
    conf = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("listen/endpoints", json.dumps(secure_endpoints(listen)))
    conf.insert_json5("connect/endpoints", json.dumps(secure_endpoints(connect)))
    conf.insert_json5("scouting/multicast/enabled", "false")
    for section, value in router_settings(profile, certs, instance).items():
        conf.insert_json5(section, json.dumps(value))
    return router.apply(conf, profile.site.site_id)


def dump(settings: dict[str, Any]) -> str:
    return json.dumps(settings, indent=2)
