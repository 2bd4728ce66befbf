within SoftPCC;
package Plant "Hand-written parts of the PCC dynamics: stiffness, damping, pressure map"
  function tanhStiffness "Hyperelastic stiffness c0 + c1 (tanh^2(c2 x) - 1) (REFERENCE Eq. 6-7)"
    input Real x "strain or bending angle";
    input Real c0 "stiffness scale";
    input Real c1 "stiffening term";
    input Real c2 "tanh shape";
    output Real k "stiffness";
  algorithm
    k := c0 + c1*(tanh(c2*x)^2 - 1);
  end tanhStiffness;

  function stiffnessForces "Elastic generalised forces K(q) = dUe/dq of all segments"
    input Integer N "number of segments";
    input Boolean planar "2 coordinates per segment (eps, kx) instead of 3";
    input Integer n "number of generalised coordinates, (if planar then 2 else 3)*N";
    input Real q[n] "generalised coordinates (eps, kx[, ky]) per segment";
    input SoftPCC.Types.Length L0[N] "rest lengths";
    input SoftPCC.Types.Energy a1[N] "elongation stiffness";
    input SoftPCC.Types.Energy a2[N] "elongation stiffening";
    input Real a3[N] "elongation tanh shape";
    input SoftPCC.Types.BendingStiffness a4[N] "bending stiffness";
    input SoftPCC.Types.BendingStiffness a5[N] "bending stiffening";
    input SoftPCC.Types.InverseAngle a6[N] "bending tanh shape";
    output Real K[n] "J per unit strain, J.m per unit curvature";
  protected
    Integer k = if planar then 2 else 3;
    SoftPCC.Types.Strain eps;
    SoftPCC.Types.Curvature kx;
    SoftPCC.Types.Curvature ky;
    SoftPCC.Types.Angle beta "bending angle L0 |kappa|";
    SoftPCC.Types.BendingStiffness kb;
  algorithm
    K := zeros(n);
    for i in 1:N loop
      eps := q[k*(i - 1) + 1];
      kx := q[k*(i - 1) + 2];
      ky := if planar then 0 else q[k*(i - 1) + 3];
      beta := L0[i]*sqrt(kx^2 + ky^2);
      kb := tanhStiffness(beta, a4[i], a5[i], a6[i]);
      K[k*(i - 1) + 1] := tanhStiffness(eps, a1[i], a2[i], a3[i])*eps;
      K[k*(i - 1) + 2] := kb*L0[i]^2*kx;
      if not planar then
        K[k*(i - 1) + 3] := kb*L0[i]^2*ky;
      end if;
    end for;
    annotation(Documentation(info = "<html><p>Closed form of <code>softpcc.model.dynamics</code>:
K_eps = k_e(eps) eps, K_kx = k_b(beta) L0^2 kx, K_ky = k_b(beta) L0^2 ky with
k_e(eps) = a1 + a2 (tanh^2(a3 eps) - 1), k_b(beta) = a4 + a5 (tanh^2(a6 beta) - 1),
beta = L0 |kappa|.</p></html>"));
  end stiffnessForces;

  function dampingForces "Rayleigh damping forces D = R q'"
    input Integer N "number of segments";
    input Boolean planar "2 coordinates per segment";
    input Integer n "number of generalised coordinates";
    input Real qd[n] "rates of the generalised coordinates";
    input SoftPCC.Types.StrainDamping d_eps[N] "damping of the strain rate";
    input SoftPCC.Types.CurvatureDamping d_kappa[N] "damping of each curvature rate";
    output Real D[n] "damping forces";
  protected
    Integer k = if planar then 2 else 3;
  algorithm
    D := zeros(n);
    for i in 1:N loop
      D[k*(i - 1) + 1] := d_eps[i]*qd[k*(i - 1) + 1];
      for j in 2:k loop
        D[k*(i - 1) + j] := d_kappa[i]*qd[k*(i - 1) + j];
      end for;
    end for;
  end dampingForces;

  function inputMatrix "Pressure map H (REFERENCE Eq. 9, corrected): tau = H u"
    input Integer N "number of segments";
    input Boolean planar "2 coordinates per segment (drops the ky row)";
    input Integer n "number of generalised coordinates";
    input SoftPCC.Types.Length L0[N] "rest lengths";
    input SoftPCC.Types.Area A_b[N] "effective area of one bellow";
    input SoftPCC.Types.Length r_b[N] "distance of the bellow axes from the backbone";
    output Real H[n, 3*N] "J/Pa (strain rows), J.m/Pa (curvature rows)";
  protected
    Integer k = if planar then 2 else 3;
    Real ae "A L0";
    Real ak "A L0 r_b";
    SoftPCC.Types.Angle gam;
  algorithm
    H := zeros(n, 3*N);
    for i in 1:N loop
      ae := A_b[i]*L0[i];
      ak := ae*r_b[i];
      for j in 1:3 loop
        gam := (j - 1)*2*3.14159265358979323846/3;
        H[k*(i - 1) + 1, 3*(i - 1) + j] := ae;
        H[k*(i - 1) + 2, 3*(i - 1) + j] := -ak*cos(gam);
        if not planar then
          H[k*(i - 1) + 3, 3*(i - 1) + j] := ak*sin(gam);
        end if;
      end for;
    end for;
    annotation(Documentation(info = "<html><p>Virtual work of three bellows at
gamma_j = (j - 1) 2 pi/3: rows [a_e a_e a_e], [-a_k cos gamma_j], [a_k sin gamma_j]
per segment, a_e = A L0, a_k = A L0 r_b (softpcc.model.dynamics).</p></html>"));
  end inputMatrix;
  annotation(Documentation(info = "<html><p>The parts of the plant equations that read
better by hand than generated. The plant models themselves are in <code>Robots</code>.</p></html>"));
end Plant;
