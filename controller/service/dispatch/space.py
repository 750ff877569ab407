"""The dispatch address space, declared as a table and built by one function.

``pipeline_variables`` and ``pipeline_methods`` return the table (one
:class:`VarSpec` per variable, ranges and units from the plant config);
``build_space`` turns it into nodes under ``Objects/Pipeline`` in the
namespace ``urn:oilpipe:controller``. Node ids are strings that follow the
browse path (``ns=<idx>;s=Pipeline.Stations.NPS1.SpeedCommand``), so a SCADA
configuration survives a restart. Analog values are ``AnalogItemType``
variables with ``EURange`` and ``EngineeringUnits`` (UNECE codes, OPC UA
Part 8); every object on a path is created on the way. The alarms'
condition objects below ``Pipeline/Alarms`` are made by
:mod:`controller.service.dispatch.events`.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

from asyncua import Server, ua

from oilline.config import PlantConfig

__all__ = [
    "Unit",
    "UNITS",
    "VarSpec",
    "MethodSpec",
    "Space",
    "pipeline_variables",
    "pipeline_methods",
    "build_space",
    "unece_unit_id",
]

UNECE_URI = "http://www.opcfoundation.org/UA/units/un/cefact"


def unece_unit_id(code: str) -> int:
    """OPC UA Part 8 UnitId of a UNECE common code: its (up to 3) ASCII bytes packed big-endian."""
    v = 0
    for c in code:
        v = (v << 8) | ord(c)
    return v


@dataclass(frozen=True)
class Unit:
    code: str | None
    """UNECE Rec. 20 common code; None when the unit has none."""
    display: str
    description: str

    def eu_information(self) -> ua.EUInformation:
        return ua.EUInformation(
            NamespaceUri=UNECE_URI,
            UnitId=unece_unit_id(self.code) if self.code else -1,
            DisplayName=ua.LocalizedText(self.display),
            Description=ua.LocalizedText(self.description),
        )


UNITS: dict[str, Unit] = {
    "m3/s": Unit("MQS", "m³/s", "cubic metre per second"),
    "bar": Unit("BAR", "bar", "bar (absolute)"),
    "ms": Unit("C26", "ms", "millisecond"),
    "s": Unit("SEC", "s", "second"),
    "1": Unit("C62", "1", "one: relative pump speed, 1 = rated"),
    "m3/s/min": Unit(None, "m³/s/min", "cubic metre per second, per minute"),
}


@dataclass(frozen=True)
class VarSpec:
    path: str
    """Below ``Pipeline``, ``/``-separated browse names."""
    vtype: ua.VariantType
    description: str
    unit: str | None = None
    eu_range: tuple[float, float] | None = None
    write: str | None = None
    """Permission a client needs to write (``operate``, ``tune``); None: read-only."""
    initial: Any = None

    @property
    def name(self) -> str:
        return self.path.rsplit("/", 1)[-1]


@dataclass(frozen=True)
class MethodSpec:
    path: str
    description: str
    inputs: tuple[ua.Argument, ...] = ()
    outputs: tuple[ua.Argument, ...] = ()
    permission: str = "operate"


def _arg(name: str, vtype: ua.VariantType, description: str) -> ua.Argument:
    return ua.Argument(Name=name, DataType=ua.NodeId(vtype.value), ValueRank=-1, ArrayDimensions=[],
                       Description=ua.LocalizedText(description))


_INITIAL = {
    ua.VariantType.Double: 0.0,
    ua.VariantType.Boolean: False,
    ua.VariantType.String: "",
    ua.VariantType.UInt64: 0,
    ua.VariantType.UInt16: 0,
}


def pipeline_variables(plant: PlantConfig, ranges: dict[str, tuple[float, float]], cycle_s: float) -> list[VarSpec]:
    """Every variable of ``Pipeline`` (the alarms are condition objects: :mod:`.events`)."""
    lim = plant.limits
    D, B, S = ua.VariantType.Double, ua.VariantType.Boolean, ua.VariantType.String
    flow_range = ranges.get("flow_m3_s", (0.0, 2.0))
    v = [
        VarSpec("FlowSetpoint", D, "Flow setpoint: the operator's target; the active setpoint ramps to it",
                "m3/s", (lim.flow_min_m3_s, lim.flow_max_m3_s), write="operate"),
        VarSpec("FlowSetpointActive", D, "Setpoint in use this cycle (rate-limited toward FlowSetpoint)",
                "m3/s", (lim.flow_min_m3_s, lim.flow_max_m3_s)),
        VarSpec("ControlState", S, "Mode machine state: Stopped, Starting, Auto, Fallback, Manual, Stopping"),
        VarSpec("OperationMode", S, "What sets the speeds now: mpc, pid, hold, sequence, manual, off"),
        VarSpec("ModeReason", S, "Why the mode machine is in its state"),
        VarSpec("FallbackReason", S, "Why the controller fell back; empty outside Fallback"),
        VarSpec("ControllerStatus", S, "Status of the controller in command (ok, setpoint_unreachable, hold, ...)"),
        VarSpec("Flow", D, "Validated flow at the meter (Uncertain: last good value, the reading is bad)",
                "m3/s", flow_range),
        VarSpec("FlowEstimate", D, "Kalman flow estimate (Uncertain when the controller gives none)",
                "m3/s", flow_range),
        VarSpec("DisturbanceEstimate", D, "Estimated flow disturbance (Uncertain when none)", "m3/s", (-1.0, 1.0)),
        VarSpec("ModelParameterA", D, "Identified discrete pole a of the flow model (Uncertain when none)",
                "1", (0.0, 1.0)),
        VarSpec("SetpointReachable", B, "False while the controller reports the setpoint cannot be held", initial=True),
        VarSpec("PlantLinkOk", B, "The plant's tags were read this cycle", initial=True),
        VarSpec("BadSignals", S, "Signals failing validation this cycle, tag:reason, comma-separated"),
        VarSpec("ControllerTime", D, "Controller clock of the last cycle", "s", (0.0, 1e12)),
        VarSpec("CycleCount", ua.VariantType.UInt64, "Cycles run since the service started"),
        VarSpec("CycleOverruns", ua.VariantType.UInt64, "Cycles that missed their deadline"),
        VarSpec("LastCycleMs", D, "Compute time of the last cycle", "ms", (0.0, cycle_s * 1e3)),
        VarSpec("SolverStatus", S, "QP solver status of the MPC ('none' without an MPC in command)", initial="none"),
        VarSpec("Lineup/Active", S, "Stations running as the controller plans them, e.g. NPS1+NPS2 or NPS1"),
        VarSpec("Lineup/Advised", S, "Line-up that would hold the setpoint the running one cannot; empty if none "
                "(apply it with ApplyLineup)"),
        VarSpec("Lineup/Ranges", S, "Steady flow range of every line-up within every limit at the estimated "
                "viscosity, m3/s"),
        VarSpec("Lineup/Change", S, "The line-up change in progress; empty if none"),
    ]
    for k, st in enumerate(plant.pipeline.stations[:2]):
        p = f"Stations/{st.name}"
        tag = st.name.lower()
        v += [
            VarSpec(f"{p}/SpeedCommand", D, f"{st.name} speed command sent to the drive", "1", (0.0, st.speed_max)),
            VarSpec(f"{p}/ManualSpeed", D, f"{st.name} speed in Manual (writable in Manual only)",
                    "1", (st.speed_min, st.speed_max), write="operate"),
            VarSpec(f"{p}/ActualSpeed", D, f"{st.name} speed fed back by the drive",
                    "1", ranges.get(f"{tag}_speed", (0.0, 1.5))),
            VarSpec(f"{p}/SuctionPressure", D, f"{st.name} suction pressure (absolute)",
                    "bar", ranges.get(f"{tag}_suction_pressure_bar", (0.0, 100.0))),
            VarSpec(f"{p}/DischargePressure", D, f"{st.name} discharge pressure (absolute)",
                    "bar", ranges.get(f"{tag}_discharge_pressure_bar", (0.0, 100.0))),
            VarSpec(f"{p}/Running", B, f"{st.name} run command"),
        ]
        del k
    v += [
        VarSpec("Tuning/SetpointRampRate", D, "Rate of the active setpoint toward a new target (engineer)",
                "m3/s/min", (0.0, 10.0), write="tune"),
        VarSpec("Tuning/SetpointMinInterval", D, "Least time between two accepted setpoint writes", "s", (0.0, 3600.0)),
        VarSpec("Tuning/OperatingController", S, "Controller in Auto (mpc or pid)"),
        VarSpec("Tuning/CycleTime", D, "Control cycle", "s", (0.0, 3600.0)),
        VarSpec("Tuning/PidGain", D, "PID proportional gain Kc (SIMC)", "1", (0.0, 1000.0)),
        VarSpec("Tuning/PidIntegralTime", D, "PID integral time Ti (SIMC)", "s", (0.0, 36000.0)),
    ]
    return v


def pipeline_methods() -> list[MethodSpec]:
    S = ua.VariantType.String
    return [
        MethodSpec("Start", "Start the line from Stopped: the start-up sequence, then Auto"),
        MethodSpec("Stop", "Controlled stop to Stopped"),
        MethodSpec("SetMode", "Change the operation mode",
                   inputs=(_arg("Mode", S, "Auto, Manual or Fallback"),)),
        MethodSpec("ApplyLineup", "Change the running stations by a planned sequence: the advised line-up, "
                   "or the stations named",
                   inputs=(_arg("Stations", S, "empty for the advised line-up, or station names joined by '+' "
                                               "or ',' (e.g. NPS1)"),),
                   outputs=(_arg("Change", S, "the change started"),)),
        MethodSpec("AcknowledgeAll", "Acknowledge every unacknowledged alarm",
                   outputs=(_arg("Acknowledged", ua.VariantType.UInt32, "number of alarms acknowledged"),)),
    ]


@dataclass
class Space:
    idx: int
    nodes: dict[str, ua.NodeId] = field(default_factory=dict)
    """Path (``""`` for Pipeline itself) -> node id, for objects, variables and methods."""
    specs: dict[ua.NodeId, VarSpec] = field(default_factory=dict)
    methods: dict[ua.NodeId, MethodSpec] = field(default_factory=dict)

    def id(self, path: str) -> ua.NodeId:
        return self.nodes[path]

    def owns(self, nodeid: ua.NodeId) -> bool:
        return nodeid.NamespaceIndex == self.idx


def _sid(path: str) -> str:
    return "Pipeline" + ("." + path.replace("/", ".") if path else "")


async def _add_variable(server: Server, parent: ua.NodeId, idx: int, spec: VarSpec) -> ua.NodeId:
    nodeid = ua.NodeId(_sid(spec.path), idx)
    analog = spec.unit is not None
    item = ua.AddNodesItem()
    item.RequestedNewNodeId = nodeid
    item.BrowseName = ua.QualifiedName(spec.name, idx)
    item.NodeClass = ua.NodeClass.Variable
    item.ParentNodeId = parent
    item.ReferenceTypeId = ua.NodeId(ua.ObjectIds.HasComponent)
    item.TypeDefinition = ua.NodeId(ua.ObjectIds.AnalogItemType if analog else ua.ObjectIds.BaseDataVariableType)
    attrs = ua.VariableAttributes()
    attrs.DisplayName = ua.LocalizedText(spec.name)
    attrs.Description = ua.LocalizedText(spec.description)
    attrs.DataType = ua.NodeId(spec.vtype.value)
    initial = spec.initial if spec.initial is not None else _INITIAL[spec.vtype]
    attrs.Value = ua.Variant(initial, spec.vtype)
    attrs.ValueRank = ua.ValueRank.Scalar
    attrs.ArrayDimensions = None
    attrs.WriteMask = attrs.UserWriteMask = 0
    attrs.Historizing = False
    level = ua.AccessLevel.CurrentRead.mask | (ua.AccessLevel.CurrentWrite.mask if spec.write else 0)
    attrs.AccessLevel = level
    attrs.UserAccessLevel = level
    attrs.MinimumSamplingInterval = 0.0
    item.NodeAttributes = attrs
    res = await server.iserver.isession.add_nodes([item])
    res[0].StatusCode.check()
    var = server.get_node(nodeid)
    if analog:
        if spec.eu_range is None:
            raise ValueError(f"{spec.path}: an analog variable needs a range")
        lo, hi = spec.eu_range
        await var.add_property(ua.NodeId(_sid(spec.path) + ".EURange", idx), ua.QualifiedName("EURange", 0),
                               ua.Range(Low=float(lo), High=float(hi)), datatype=ua.ObjectIds.Range)
        await var.add_property(ua.NodeId(_sid(spec.path) + ".EngineeringUnits", idx),
                               ua.QualifiedName("EngineeringUnits", 0), UNITS[spec.unit].eu_information(),
                               datatype=ua.ObjectIds.EUInformation)
    return nodeid


async def build_space(
    server: Server,
    idx: int,
    variables: Iterable[VarSpec],
    methods: Iterable[MethodSpec],
    method_callback: Callable[..., Any],
) -> Space:
    """Create ``Objects/Pipeline`` with every object on the way to the variables and methods."""
    space = Space(idx=idx)
    objects = server.nodes.objects
    pipeline = await objects.add_object(ua.NodeId(_sid(""), idx), ua.QualifiedName("Pipeline", idx))
    await pipeline.write_attribute(ua.AttributeIds.Description, ua.DataValue(ua.Variant(
        ua.LocalizedText("Main oil pipeline: flow control, two pumping stations"))))
    space.nodes[""] = pipeline.nodeid

    async def parent_of(path: str) -> ua.NodeId:
        head = path.rsplit("/", 1)[0] if "/" in path else ""
        if head not in space.nodes:
            grand = await parent_of(head)
            obj = await server.get_node(grand).add_object(ua.NodeId(_sid(head), idx),
                                                          ua.QualifiedName(head.rsplit("/", 1)[-1], idx))
            space.nodes[head] = obj.nodeid
        return space.nodes[head]

    for spec in variables:
        nodeid = await _add_variable(server, await parent_of(spec.path), idx, spec)
        space.nodes[spec.path] = nodeid
        space.specs[nodeid] = spec
    for m in methods:
        parent = server.get_node(await parent_of(m.path))
        node = await parent.add_method(ua.NodeId(_sid(m.path), idx), ua.QualifiedName(m.path.rsplit("/", 1)[-1], idx),
                                       method_callback, list(m.inputs), list(m.outputs))
        await node.write_attribute(ua.AttributeIds.Description, ua.DataValue(ua.Variant(ua.LocalizedText(m.description))))
        space.nodes[m.path] = node.nodeid
        space.methods[node.nodeid] = m
    return space
