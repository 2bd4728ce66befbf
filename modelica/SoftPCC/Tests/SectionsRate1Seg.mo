within SoftPCC.Tests;
model SectionsRate1Seg "The sections plant's accelerations at a given state and pressures"
  parameter Real q1 = 0.02, q2 = 3.0, q3 = 0.004, q4 = -1.5, q5 = -0.003, q6 = 2.0
    "start coordinates (eps, kx, then the deviations of sections 1, 2), 1 and 1/m";
  parameter Real qd1 = 0.1, qd2 = -5.0, qd3 = 0.05, qd4 = 2.0, qd5 = -0.04, qd6 = -3.0
    "start rates, 1/s and 1/(m.s)";
  parameter SoftPCC.Types.Pressure u1 = 20e3, u2 = -10e3, u3 = 5e3 "constant bellow pressures";
  SoftPCC.Robots.Seg1PlanarS3.Plant plant(u = {u1, u2, u3},
    eps(start = {q1}), kx(start = {q2}),
    eps_dev(start = {{q3, q5}}), kx_dev(start = {{q4, q6}}),
    eps_dot(start = {qd1}), kx_dot(start = {qd2}),
    eps_dev_dot(start = {{qd3, qd5}}), kx_dev_dot(start = {{qd4, qd6}}))
    "the sections plant, 1 planar segment of 3 sections";
  // scalars: Rumoca 0.10's with_params (one compile, many states) takes scalars only
  Real qdd[6] "generalised accelerations, in the order of q1 .. q6";
equation
  qdd = {der(plant.eps_dot[1]), der(plant.kx_dot[1]), der(plant.eps_dev_dot[1, 1]),
    der(plant.kx_dev_dot[1, 1]), der(plant.eps_dev_dot[1, 2]), der(plant.kx_dev_dot[1, 2])};
  annotation(Documentation(info = "<html><p>At t = 0, <code>qdd</code> is the right-hand side
of the plant's equation of motion at (q, qd, u); <code>tests/test_modelica.py</code> compares
it with the CasADi model (<code>softpcc.model.sections.sections_plant_model</code>) at random
states.</p></html>"));
end SectionsRate1Seg;
