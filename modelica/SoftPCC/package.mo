package SoftPCC "Soft pneumatic piecewise-constant-curvature robots: plant, regulators, sensors, controller"
  annotation(
    version = "0.1.0",
    Documentation(info = "<html>
<p>Modelica models of the components that softpcc co-simulates as FMUs
(Keyvanara, Goshtasbi, Kuling, Sensors 2023, 23, 6882; dynamics of Caasenbrood et al.,
Soft Robotics 2023):</p>
<ul>
<li><code>Robots</code>: extensible PCC plants (one spatial segment, two- and four-segment planar
robots) and their model-based controllers. Their mass matrix, Coriolis and gravity forces and
kinematics are generated from the CasADi model (<code>softpcc.model.dynamics</code>) by
<code>softpcc.export.modelica</code>; stiffness, damping and the pressure map are the hand-written
functions of <code>Plant</code>.</li>
<li><code>Regulator</code>: pressure regulators (saturation, sampled transport delay, rate limit,
first-order lag), as the regulator FMU.</li>
<li><code>Sensors</code>: IMU (roll-pitch-yaw and rates) and camera (marker positions), sampled,
with seeded Gaussian noise from <code>Random</code> (xoshiro256**, splitmix64 seeding, Box-Muller,
the same generator as the FMUs' rng.h).</li>
<li><code>Control</code>: pressure allocation and a reference table.</li>
<li><code>Examples</code>: closed loops; <code>Tests</code>: models with built-in sources
that softpcc's tests simulate with Rumoca and compare with the FMUs.</li>
</ul>
<p>SI units throughout (<code>unit</code> attributes of <code>Types</code>); the package
depends on no other library.</p>
</html>"));
end SoftPCC;
