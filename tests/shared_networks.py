"""What several test modules build the same way: the two-node network (one source at
`a`, a bus `b`, one line) and central differences of a batch cost."""

import energyjax as ej
import energyjax.tuning as tn


def two_node(controller=None):
    """Node `a` with a source (InverterRLC at 80 V, `controller`, default FBLC at the
    paper's K1 = K2 = 10), node `b` a 2.2 mF bus, one 0.1 Ω / 2 µH line, 400 W at `a`
    and 600 W at `b`."""
    law = ej.FeedbackLinearization(10.0, 10.0) if controller is None else controller
    src = ej.Source(ej.InverterRLC(), v_ref=80.0, controller=law)
    return ej.Network(("a", "b"), {"a": src}, {"b": 2.2e-3}, [ej.Line("a", "b", 0.1, 2e-6)],
                      {"a": ej.ConstantLoad(400.0), "b": ej.ConstantLoad(600.0)})


def central_differences(prob, theta, profiles, h):
    """Central differences of the batch cost in each parameter, the values from
    `batch_value_and_grad`'s cost output: the compiled function the gradient came from,
    not a second compile."""
    n = theta.shape[0]
    return [(float(tn.batch_value_and_grad(prob, theta.at[i].add(h), profiles).cost)
             - float(tn.batch_value_and_grad(prob, theta.at[i].add(-h), profiles).cost))
            / (2 * h) for i in range(n)]
