"""Diagnostics: a fault memory (ISO 14229-1 Annex D), a UDS server (ISO 14229-1) on ISO-TP
(ISO 15765-2), and the tester (``clutchd diag``).

    dtc.py        the fault memory: DTC table, status bits, debounce, aging (pure)
    monitors.py   clutchd's fault detection as one test result per DTC and tick (pure)
    dids.py       the data identifiers' layout and codec (pure)
    uds.py        the UDS server: request -> response + actions (pure)
    store.py      the fault memory's file, the learned values set aside at a reset
    transport.py  can-isotp's python-can stacks and their threads
    shell.py      the service's side: stepping, saving, answering
    tester.py     ``clutchd diag``: udsoncan's client
    config.py     the ``diag:`` section
"""
