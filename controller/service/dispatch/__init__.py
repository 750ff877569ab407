"""The dispatch centre's OPC UA server and everything around it (docs/dispatch-opcua.md).

Two sides, two processes. In the cycle's process: :mod:`.supervisor` (the cycle's dispatch hook, which starts,
feeds and watches the dispatch process), :mod:`.desk` (the operators' commands and the dispatch alarms)
and :mod:`.alarms` (their evaluation). In the dispatch process: :mod:`.process`, :mod:`.server`,
:mod:`.space`, :mod:`.events`, :mod:`.access`, :mod:`.limits`, :mod:`.commands`, :mod:`.history`,
:mod:`.security`, :mod:`.users`. Both read :mod:`.config`; :mod:`.nodeset` exports the information model.
"""
