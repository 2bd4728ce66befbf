within SoftPCC;
package Control "Pressure allocation and reference tables for the controllers"
  function limitPressures "Limit three bellow pressures, keeping the bending direction (softpcc.loop.control.limit_pressures)"
    input SoftPCC.Types.Pressure u[3] "unlimited pressures";
    input SoftPCC.Types.Pressure p_min "lowest deliverable pressure";
    input SoftPCC.Types.Pressure p_max "highest deliverable pressure";
    output SoftPCC.Types.Pressure y[3] "limited pressures";
  protected
    SoftPCC.Types.Pressure mean = (u[1] + u[2] + u[3])/3 "common (strain) part";
    SoftPCC.Types.Pressure common;
    SoftPCC.Types.Pressure diff[3];
    Real s(unit = "1") "scale of the differential (bending) part";
  algorithm
    common := min(max(mean, p_min), p_max);
    diff := {u[1] - mean, u[2] - mean, u[3] - mean};
    s := 1;
    for j in 1:3 loop
      if diff[j] > 0 then
        s := min(s, (p_max - common)/diff[j]);
      elseif diff[j] < 0 then
        s := min(s, (common - p_min)/(-diff[j]));
      end if;
    end for;
    s := max(s, 0);
    y := {common + s*diff[1], common + s*diff[2], common + s*diff[3]};
  end limitPressures;

  function allocate "Bellow pressures u = H^+ tau per segment, then limited"
    input Integer N "number of segments";
    input Boolean planar "2 coordinates per segment";
    input Integer n "number of generalised coordinates";
    input Real H[n, 3*N] "pressure map";
    input Real tau[n] "wanted generalised forces";
    input SoftPCC.Types.Pressure p_min "lowest deliverable pressure";
    input SoftPCC.Types.Pressure p_max "highest deliverable pressure";
    output SoftPCC.Types.Pressure u[3*N] "commanded pressures";
  protected
    Integer k = if planar then 2 else 3;
    Real A[3, 3] "H_i H_i^T (planar: the 2x2 block, padded)";
    Real b[3];
    Real x[3];
    Real det;
    SoftPCC.Types.Pressure ui[3];
  algorithm
    u := zeros(3*N);
    for i in 1:N loop
      A := zeros(3, 3);
      b := zeros(3);
      for r in 1:k loop
        b[r] := tau[k*(i - 1) + r];
        for c in 1:k loop
          for j in 1:3 loop
            A[r, c] := A[r, c] + H[k*(i - 1) + r, 3*(i - 1) + j]*H[k*(i - 1) + c, 3*(i - 1) + j];
          end for;
        end for;
      end for;
      if planar then
        A[3, 3] := 1;
      end if;
      // x = (H_i H_i^T)^-1 tau_i by Cramer's rule; u_i = H_i^T x (minimum norm, = H_i^-1 tau_i if square)
      det := A[1, 1]*(A[2, 2]*A[3, 3] - A[2, 3]*A[3, 2]) - A[1, 2]*(A[2, 1]*A[3, 3] - A[2, 3]*A[3, 1])
        + A[1, 3]*(A[2, 1]*A[3, 2] - A[2, 2]*A[3, 1]);
      x[1] := (b[1]*(A[2, 2]*A[3, 3] - A[2, 3]*A[3, 2]) - A[1, 2]*(b[2]*A[3, 3] - A[2, 3]*b[3])
        + A[1, 3]*(b[2]*A[3, 2] - A[2, 2]*b[3]))/det;
      x[2] := (A[1, 1]*(b[2]*A[3, 3] - A[2, 3]*b[3]) - b[1]*(A[2, 1]*A[3, 3] - A[2, 3]*A[3, 1])
        + A[1, 3]*(A[2, 1]*b[3] - b[2]*A[3, 1]))/det;
      x[3] := (A[1, 1]*(A[2, 2]*b[3] - b[2]*A[3, 2]) - A[1, 2]*(A[2, 1]*b[3] - b[2]*A[3, 1])
        + b[1]*(A[2, 1]*A[3, 2] - A[2, 2]*A[3, 1]))/det;
      ui := zeros(3);
      for j in 1:3 loop
        for r in 1:k loop
          ui[j] := ui[j] + H[k*(i - 1) + r, 3*(i - 1) + j]*x[r];
        end for;
      end for;
      ui := limitPressures(ui, p_min, p_max);
      for j in 1:3 loop
        u[3*(i - 1) + j] := ui[j];
      end for;
    end for;
  end allocate;

  function interpolate "Linear interpolation in a table; the end values are held outside it"
    input Real table[:, :] "first column: increasing time, then one column per signal";
    input Integer column "column of the signal (2 ..)";
    input Real t "time";
    output Real y "interpolated value";
  protected
    Integer m = size(table, 1);
  algorithm
    y := table[1, column];
    if t >= table[m, 1] then
      y := table[m, column];
    else
      for j in 1:m - 1 loop
        if t >= table[j, 1] and t < table[j + 1, 1] then
          y := table[j, column] + (table[j + 1, column] - table[j, column])*(t - table[j, 1])/(table[j + 1, 1] - table[j, 1]);
        end if;
      end for;
    end if;
  end interpolate;
  annotation(Documentation(info = "<html><p>The allocation of <code>softpcc.loop.control</code>:
u = H_i^+ tau_i per segment (minimum norm; H_i is square for spatial segments), the common part
clipped to the pressure range and the differential part scaled until all three bellows fit.
The controllers themselves are generated per robot in <code>Robots</code>.</p></html>"));
end Control;
