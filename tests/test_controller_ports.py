"""One port contract, two stations: the controller connects to either through the same ports."""

from twin import ports
from twin.ports import PUBLIC_PORTS, public_port_names
from twin.scenario import LoadScenario


def test_sim_and_hardware_stations_export_the_same_public_ports():
    from twin.station import MakeStation

    s = LoadScenario()
    sim = MakeStation(s)
    hw = MakeStation(s, hardware=True)  # builds without touching I/O
    assert public_port_names(sim) == public_port_names(hw)
    assert public_port_names(hw) == {"inputs": set(PUBLIC_PORTS["inputs"]),
                                     "outputs": set(PUBLIC_PORTS["outputs"])}
    sim_outputs = {sim.get_output_port(i).get_name() for i in range(sim.num_output_ports())}
    assert all(n.startswith(ports.TRUTH_PREFIX) for n in sim_outputs - set(PUBLIC_PORTS["outputs"]))
    hw_outputs = {hw.get_output_port(i).get_name() for i in range(hw.num_output_ports())}
    assert not any(n.startswith(ports.TRUTH_PREFIX) for n in hw_outputs)
    for name in PUBLIC_PORTS["outputs"]:
        a, b = sim.GetOutputPort(name), hw.GetOutputPort(name)
        assert a.get_data_type() == b.get_data_type(), name
        assert a.size() == b.size(), name


def test_controller_uses_only_public_station_ports():
    import numpy as np

    from twin.controller import MakeController
    from twin.hardware import MakeHardwareStation

    class Zero:
        n = 3

        def predict(self, batch):
            return np.zeros(len(batch), dtype=int), np.full((len(batch), 7), 1 / 7)

    s = LoadScenario()
    c = MakeController(s, classifier=Zero())
    ins = {c.get_input_port(i).get_name() for i in range(c.num_input_ports())}
    assert ins <= set(PUBLIC_PORTS["outputs"])
    hw = MakeHardwareStation(s)
    hw_ins = {hw.get_input_port(i).get_name() for i in range(hw.num_input_ports())}
    assert hw_ins <= {c.get_output_port(i).get_name() for i in range(c.num_output_ports())}
