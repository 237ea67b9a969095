"""``clutchd diag``: the workshop's tester, a thin CLI on udsoncan's client over can-isotp.

    clutchd diag read-dtc [--mask 0x7F] [--snapshot]   DTCs whose status has a bit of the mask (with
                                                       --snapshot: occurrences, first/last time, inputs)
    clutchd diag read DID [DID ...]                    DIDs by number (0x0100) or name (alpha)
    clutchd diag clear-dtc [--group 0xFFFFFF]          extended session, SecurityAccess, 0x14
    clutchd diag reset-adaptation                      extended session, SecurityAccess, RID 0x0201

The bus is the config's ``can:`` section, or ``--bus IFACE:CHANNEL`` / ``--interface``
and ``--channel``; the IDs and the SecurityAccess secret are the config's ``diag:``
section (``--secret HEX`` overrides). A negative response prints its NRC and exits 1.
Needs the ``diag`` extra (udsoncan).
"""

from __future__ import annotations

import argparse
import sys
import time
from contextlib import contextmanager

from clutchd.diag import dids as did_table
from clutchd.diag.dtc import DTC_TABLE, GROUP_ALL_DTC, STATUS_AVAILABILITY_MASK
from clutchd.diag.transport import isotp_params
from clutchd.diag.uds import (EXT_AGING, EXT_ALL_RECORDS, EXT_FIRST_S, EXT_LAST_S, EXT_OCCURRENCES,
                              EXT_RECORD_BYTES, RID_RESET_ADAPTATION, SESSION_EXTENDED, U32_MAX,
                              security_key)

EXIT_OK, EXIT_RUNTIME, EXIT_USAGE = 0, 1, 2
SECURITY_LEVEL = 1
STATUS_BIT_NAMES = ("testFailed", "testFailedThisOperationCycle", "pendingDTC", "confirmedDTC",
                    "testNotCompletedSinceLastClear", "testFailedSinceLastClear",
                    "testNotCompletedThisOperationCycle", "warningIndicatorRequested")
DEFAULT_TIMEOUT_S = 2.0


def _codec(did: did_table.Did):
    import udsoncan

    class Codec(udsoncan.DidCodec):
        def encode(self, *args, **kwargs) -> bytes:
            raise NotImplementedError(f"DID {did.did:#06x} is read-only")

        def decode(self, data: bytes):
            return did_table.decode(did, bytes(data))

        def __len__(self) -> int:
            return did.size

    return Codec()


def client_config(secret: bytes, timeout_s: float = DEFAULT_TIMEOUT_S) -> dict:
    """udsoncan's client configuration for clutchd: every DID's codec, the security algorithm."""
    from udsoncan.configs import default_client_config

    config = dict(default_client_config)
    config["data_identifiers"] = {d.did: _codec(d) for d in did_table.DIDS}
    config["security_algo"] = lambda level, seed, params: security_key(params, bytes(seed))
    config["security_algo_params"] = secret
    config["request_timeout"] = timeout_s
    config["p2_timeout"] = timeout_s
    # the server's P2 (announced by DiagnosticSessionControl) is for an ECU on its own core; a
    # tester on a laptop waits ``timeout_s`` whatever it says
    config["use_server_timing"] = False
    config["exception_on_negative_response"] = True
    return config


@contextmanager
def connect(can_kwargs: dict, diag, secret: bytes | None = None, timeout_s: float = DEFAULT_TIMEOUT_S,
            bus=None):
    """A udsoncan ``Client`` talking to clutchd (physical addressing) on a new bus (or ``bus``)."""
    import can
    import isotp
    from udsoncan.client import Client
    from udsoncan.connections import PythonIsoTpConnection

    own = bus is None
    if own:
        bus = can.Bus(**can_kwargs)
    notifier = can.Notifier(bus, [], timeout=0.1)
    try:
        address = isotp.Address(isotp.AddressingMode.Normal_11bits, txid=diag.request_id, rxid=diag.response_id)
        stack = isotp.NotifierBasedCanStack(bus, notifier, address=address, params=isotp_params(diag))
        conn = PythonIsoTpConnection(stack)
        with Client(conn, config=client_config(secret if secret is not None else diag.secret, timeout_s)) as client:
            yield client
    finally:
        notifier.stop()
        if own:
            bus.shutdown()


def _stamp(unix_s: int) -> str:
    if unix_s == U32_MAX:
        return "unknown"
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(unix_s))


def status_text(status: int) -> str:
    return ", ".join(name for bit, name in enumerate(STATUS_BIT_NAMES) if status >> bit & 1) or "-"


def parse_did(text: str) -> int:
    if text in did_table.BY_NAME:
        return did_table.BY_NAME[text].did
    try:
        did = int(text, 0)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: not a DID number or one of "
                                         f"{', '.join(did_table.BY_NAME)}") from None
    if not 0 <= did <= 0xFFFF:
        raise argparse.ArgumentTypeError(f"{text!r}: a DID is 16 bits")
    return did


def _byte(text: str) -> int:
    value = int(text, 0)
    if not 0 <= value <= 0xFF:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a byte")
    return value


def _group(text: str) -> int:
    value = int(text, 0)
    if not 0 <= value <= GROUP_ALL_DTC:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a 3-byte DTC group")
    return value


# ------------------------------------------------------------ subcommands

def read_dtc(client, mask: int, snapshot: bool, out=None) -> None:
    out = out or sys.stdout
    texts = {d.code: d.text for d in DTC_TABLE}
    response = client.get_dtc_by_status_mask(mask)
    dtcs = response.service_data.dtcs
    print(f"{len(dtcs)} DTC(s) with status & {mask:#04x} (availability mask "
          f"{response.service_data.status_availability.get_byte_as_int():#04x})", file=out)
    for dtc in dtcs:
        print(f"{dtc.id:06X} status {dtc.status.get_byte_as_int():#04x} [{status_text(dtc.status.get_byte_as_int())}] "
              f"{texts.get(dtc.id, '')}", file=out)
        if snapshot:
            ext = client.get_dtc_extended_data_by_dtc_number(dtc.id, record_number=EXT_ALL_RECORDS,
                                                             data_size=EXT_RECORD_BYTES).service_data.dtcs[0]
            records = {r.record_number: int.from_bytes(r.raw_data, "big") for r in ext.extended_data}
            if records:
                print(f"    occurrences {records[EXT_OCCURRENCES]}, fault-free cycles {records[EXT_AGING]}, "
                      f"first {_stamp(records[EXT_FIRST_S])}, last {_stamp(records[EXT_LAST_S])}", file=out)
            snap = client.get_dtc_snapshot_by_dtc_number(dtc.id, record_number=1).service_data.dtcs[0]
            for record in snap.snapshots:
                values = ", ".join(f"{k}={v:g}" for k, v in record.data.items())
                print(f"    snapshot {record.record_number} DID {record.did:#06x}: {values}", file=out)


def read_dids(client, dids: list[int], out=None) -> None:
    out = out or sys.stdout
    values = client.read_data_by_identifier(dids).service_data.values
    for did in dids:
        name = did_table.BY_ID[did].name if did in did_table.BY_ID else "?"
        value = values[did]
        text = value if isinstance(value, str) else ", ".join(f"{k}={v:g}" for k, v in value.items())
        print(f"{did:#06x} {name}: {text}", file=out)


def unlock(client) -> None:
    client.change_session(SESSION_EXTENDED)
    client.unlock_security_access(SECURITY_LEVEL)


def reset_adaptation(client, out=None) -> None:
    out = out or sys.stdout
    unlock(client)
    client.start_routine(RID_RESET_ADAPTATION)
    print("adaptation reset to nominal values", file=out)


def clear_dtc(client, group: int, out=None) -> None:
    out = out or sys.stdout
    unlock(client)
    client.clear_dtc(group)
    print(f"DTCs cleared (group {group:06X})", file=out)


def cmd_diag(args) -> int:
    from udsoncan.exceptions import NegativeResponseException, TimeoutException

    from clutchd import config as config_mod

    cfg = config_mod.load(args.config)
    can_kwargs = dict(cfg.can)
    if args.bus:
        can_kwargs = dict(args.bus)
    if args.interface:
        can_kwargs["interface"] = args.interface
    if args.channel:
        can_kwargs["channel"] = args.channel
    try:
        secret = bytes.fromhex(args.secret) if args.secret else None
    except ValueError:
        print("clutchd diag: --secret: expected hex digits", file=sys.stderr)
        return EXIT_USAGE
    try:
        with connect(can_kwargs, cfg.diag, secret, args.timeout) as client:
            if args.diag_command == "read-dtc":
                read_dtc(client, args.mask, args.snapshot)
            elif args.diag_command == "read":
                read_dids(client, args.dids)
            elif args.diag_command == "reset-adaptation":
                reset_adaptation(client)
            elif args.diag_command == "clear-dtc":
                clear_dtc(client, args.group)
    except NegativeResponseException as exc:
        r = exc.response
        print(f"clutchd diag: negative response to service {r.service.get_name()}: NRC {r.code:#04x} "
              f"{r.code_name}", file=sys.stderr)
        return EXIT_RUNTIME
    except TimeoutException as exc:
        print(f"clutchd diag: no response from clutchd ({exc})", file=sys.stderr)
        return EXIT_RUNTIME
    except Exception as exc:  # noqa: BLE001 - python-can and udsoncan raise many types
        print(f"clutchd diag: {type(exc).__name__}: {exc}", file=sys.stderr)
        return EXIT_RUNTIME
    return EXIT_OK


def add_subparser(sub) -> argparse.ArgumentParser:
    from clutchd.cli import parse_bus

    p = sub.add_parser("diag", help="the tester: read DTCs and data, reset the adaptation (UDS on ISO-TP)",
                       description="A UDS tester for clutchd (udsoncan's client; the `diag` extra). IDs and "
                                   "the SecurityAccess secret come from the config's diag: section.")
    p.add_argument("--config", metavar="FILE", action="append",
                   help="YAML config whose can: and diag: sections are used; repeat to merge")
    p.add_argument("--bus", type=parse_bus, metavar="IFACE:CHANNEL", help="override can: (e.g. socketcan:can0)")
    p.add_argument("--interface", help="python-can interface (overrides can.interface)")
    p.add_argument("--channel", help="python-can channel (overrides can.channel)")
    p.add_argument("--secret", metavar="HEX", help="SecurityAccess secret (default: diag.security_secret)")
    p.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT_S, metavar="S",
                   help="response timeout (default: %(default)s s)")
    ds = p.add_subparsers(dest="diag_command", metavar="WHAT", required=True)
    r = ds.add_parser("read-dtc", help="DTCs by status mask (ReadDTCInformation 0x02)")
    r.add_argument("--mask", type=_byte, default=STATUS_AVAILABILITY_MASK, help="status mask (default: 0x7F)")
    r.add_argument("--snapshot", action="store_true",
                   help="also each DTC's extended data (0x06: occurrences, times) and snapshot (0x04)")
    d = ds.add_parser("read", help="data identifiers (ReadDataByIdentifier)")
    d.add_argument("dids", nargs="+", type=parse_did, metavar="DID",
                   help=f"number or name: {', '.join(n for n in did_table.BY_NAME if n != 'inputs_snapshot')}")
    ds.add_parser("reset-adaptation", help="learned values back to nominal (RoutineControl 0x0201)")
    c = ds.add_parser("clear-dtc", help="clear the fault memory (ClearDiagnosticInformation)")
    c.add_argument("--group", type=_group, default=GROUP_ALL_DTC, help="DTC or 0xFFFFFF (all, default)")
    p.set_defaults(func=cmd_diag)
    return p
