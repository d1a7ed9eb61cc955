//! MJCF snippets the task scenes are built from: boxes, cylinders and capsules with the
//! scene's contact classes, in a body's frame. Sizes are MuJoCo's (half-extents for boxes).

/// A box geom.
pub fn bx(name: &str, pos: [f64; 3], half: [f64; 3], class: &str) -> String {
    format!(
        r#"<geom name="{name}" class="{class}" type="box" pos="{}" size="{}"/>
"#,
        v(pos),
        v(half)
    )
}

/// A box geom with its own rgba.
pub fn bx_rgba(name: &str, pos: [f64; 3], half: [f64; 3], class: &str, rgba: &str) -> String {
    format!(
        r#"<geom name="{name}" class="{class}" type="box" pos="{}" size="{}" rgba="{rgba}"/>
"#,
        v(pos),
        v(half)
    )
}

/// A cylinder geom along `from`..`to`.
pub fn cyl(name: &str, from: [f64; 3], to: [f64; 3], radius: f64, class: &str) -> String {
    format!(
        r#"<geom name="{name}" class="{class}" type="cylinder" fromto="{} {}" size="{radius:.4}"/>
"#,
        v(from),
        v(to)
    )
}

/// A capsule geom along `from`..`to`.
pub fn cap(name: &str, from: [f64; 3], to: [f64; 3], radius: f64, class: &str) -> String {
    format!(
        r#"<geom name="{name}" class="{class}" type="capsule" fromto="{} {}" size="{radius:.4}"/>
"#,
        v(from),
        v(to)
    )
}

/// A vertical cylinder geom (axis z) centred at `pos`.
pub fn vcyl(name: &str, pos: [f64; 3], radius: f64, half_height: f64, class: &str) -> String {
    format!(
        r#"<geom name="{name}" class="{class}" type="cylinder" pos="{}" size="{radius:.4} {half_height:.4}"/>
"#,
        v(pos)
    )
}

/// How stiffly MuJoCo enforces a joint's dry friction ("timeconst dampratio"): its default,
/// 0.02 s, lets a door held only by friction creep a few degrees a second; at 0.004 s (twice the
/// time step) it holds.
pub const FRICTION_SOLREF: &str = "0.004 1";

/// A hinge joint with a little dry friction (0.02 N m).
pub fn hinge(name: &str, axis: [f64; 3], range: (f64, f64), damping: f64) -> String {
    hinge_f(name, axis, range, damping, 0.02)
}

/// A hinge joint with dry friction `friction` (N m): a panel whose gravity torque stays
/// below it holds its angle when let go.
pub fn hinge_f(name: &str, axis: [f64; 3], range: (f64, f64), damping: f64, friction: f64) -> String {
    format!(
        r#"<joint name="{name}" type="hinge" axis="{}" range="{:.4} {:.4}" damping="{damping}" frictionloss="{friction}" solreffriction="{FRICTION_SOLREF}"/>
"#,
        v(axis),
        range.0,
        range.1
    )
}

/// Opens the body of a loose object at world position `pos` turned `yaw` about z, with its
/// free joint `<name>_free`; the caller adds its inertial and geoms and closes the body.
pub fn free_body(name: &str, pos: nalgebra::Vector3<f64>, yaw: f64) -> String {
    format!(
        "<body name=\"{name}\" pos=\"{:.5} {:.5} {:.5}\" euler=\"0 0 {:.5}\">\n{}",
        pos.x,
        pos.y,
        pos.z,
        yaw,
        free(&format!("{name}_free"))
    )
}

/// A free joint.
pub fn free(name: &str) -> String {
    format!(
        r#"<freejoint name="{name}"/>
"#
    )
}

/// A body's inertial element (a box-shaped mass, so light panels get plausible inertia).
pub fn inertial(pos: [f64; 3], mass: f64, half: [f64; 3]) -> String {
    let [a, b, c] = half.map(|h| 2.0 * h);
    let i = [mass * (b * b + c * c) / 12.0, mass * (a * a + c * c) / 12.0, mass * (a * a + b * b) / 12.0];
    format!(
        r#"<inertial pos="{}" mass="{mass}" diaginertia="{:.3e} {:.3e} {:.3e}"/>
"#,
        v(pos),
        i[0].max(1e-6),
        i[1].max(1e-6),
        i[2].max(1e-6)
    )
}

/// A handle sleeve that turns freely about its own axis (local y) on an axle held by the
/// parent's posts: a body at `center` with a hinge and a cylinder of `half_len` and `radius`.
/// A grip on it stays put while the panel it is mounted on swings.
pub fn spinning_bar(name: &str, center: [f64; 3], half_len: f64, radius: f64) -> String {
    sleeve(name, name, center, Axis::Y, half_len, radius, r#"mass="0.03" diaginertia="2e-5 2e-6 2e-5""#)
}

/// The local axis a [`sleeve`] turns about.
#[derive(Clone, Copy, Debug)]
pub enum Axis {
    Y,
    Z,
}

/// A sleeve turning freely about its own `axis`: a body `body` at `center` with a hinge
/// (`<body>_spin`) and a cylinder `geom` of `half_len` and `radius` along that axis;
/// `inertial` holds the `mass` and `diaginertia` attributes.
pub fn sleeve(
    body: &str,
    geom: &str,
    center: [f64; 3],
    axis: Axis,
    half_len: f64,
    radius: f64,
    inertial: &str,
) -> String {
    let (dir, from, to) = match axis {
        Axis::Y => ("0 1 0", [0.0, -half_len, 0.0], [0.0, half_len, 0.0]),
        Axis::Z => ("0 0 1", [0.0, 0.0, -half_len], [0.0, 0.0, half_len]),
    };
    format!(
        r#"<body name="{body}" pos="{}">
<inertial pos="0 0 0" {inertial}/>
<joint name="{body}_spin" type="hinge" axis="{dir}" damping="0.001"/>
{}</body>
"#,
        v(center),
        cyl(geom, from, to, radius, "handle")
    )
}

/// Dry friction of a box lid's hinge (N m), above the lid's largest gravity torque.
pub const LID_FRICTION: f64 = 0.5;

/// An open box (walls `t` = 1 cm) of outer half extents `hx`, `hy` and height `h` with a lid
/// hinged along its back top edge (joint `<prefix>_lid_hinge`, 0 closed to 2.3 rad) and a
/// spinning grip bar `bar_r` from the hinge and `bar_up` above the lid's face, on two posts.
/// Bodies `<prefix>` (the box, at the base pose `attrs`) and `<prefix>_lid`.
pub fn lidded_box(prefix: &str, attrs: &str, [hx, hy, h]: [f64; 3], bar_r: f64, bar_up: f64) -> String {
    let t = 0.01;
    let mut b = format!("<body name=\"{prefix}\" {attrs}>\n");
    b += &bx(&format!("{prefix}_bottom"), [0.0, 0.0, t / 2.0], [hx, hy, t / 2.0], "fixed");
    b += &bx(&format!("{prefix}_front"), [-hx + t / 2.0, 0.0, h / 2.0], [t / 2.0, hy, h / 2.0], "fixed");
    b += &bx(&format!("{prefix}_back"), [hx - t / 2.0, 0.0, h / 2.0], [t / 2.0, hy, h / 2.0], "fixed");
    b += &bx(&format!("{prefix}_left"), [0.0, hy - t / 2.0, h / 2.0], [hx, t / 2.0, h / 2.0], "fixed");
    b += &bx(&format!("{prefix}_right"), [0.0, -hy + t / 2.0, h / 2.0], [hx, t / 2.0, h / 2.0], "fixed");
    b += &format!("<body name=\"{prefix}_lid\" pos=\"{hx} 0 {}\">\n", h + 0.001);
    b += &inertial([-hx, 0.0, 0.006], 0.3, [hx, hy, 0.006]);
    // 0.3 kg at about 0.1 m: at most 0.3 N m of gravity torque, held by 0.5 N m of friction.
    b += &hinge_f(&format!("{prefix}_lid_hinge"), [0.0, 1.0, 0.0], (0.0, 2.3), 0.05, LID_FRICTION);
    b += &bx(
        &format!("{prefix}_lid_panel"),
        [-hx - 0.005, 0.0, 0.006],
        [hx + 0.005, hy + 0.005, 0.006],
        "obj",
    );
    b += &spinning_bar(&format!("{prefix}_lid_bar"), [-bar_r, 0.0, bar_up], 0.04, 0.007);
    for (k, y) in [(0, -0.045), (1, 0.045)] {
        b += &bx(
            &format!("{prefix}_lid_post{k}"),
            [-bar_r, y, (bar_up + 0.012) / 2.0],
            [0.006, 0.005, (bar_up - 0.012) / 2.0 + 0.006],
            "handle",
        );
    }
    b += "</body>\n</body>\n";
    b
}

/// A visual-only site marking a region.
pub fn region(name: &str, pos: [f64; 3], half: [f64; 3]) -> String {
    format!(
        r#"<site name="{name}" type="box" pos="{}" size="{}" rgba="0.2 0.8 0.2 0.25" group="4"/>
"#,
        v(pos),
        v(half)
    )
}

/// A cabinet shell (back, two sides, top, bottom) open at the front (-x), of outer half
/// extents `half`, standing on the table, walls `t` thick. Its front plane is x = -half.x.
pub fn cabinet(prefix: &str, half: [f64; 3], t: f64) -> String {
    let [hx, hy, hz] = half;
    let mut s = String::new();
    s += &bx(&format!("{prefix}_back"), [hx - t / 2.0, 0.0, hz], [t / 2.0, hy, hz], "fixed");
    s += &bx(&format!("{prefix}_left"), [0.0, hy - t / 2.0, hz], [hx, t / 2.0, hz], "fixed");
    s += &bx(&format!("{prefix}_right"), [0.0, -hy + t / 2.0, hz], [hx, t / 2.0, hz], "fixed");
    s += &bx(&format!("{prefix}_top"), [0.0, 0.0, 2.0 * hz - t / 2.0], [hx, hy, t / 2.0], "fixed");
    s += &bx(&format!("{prefix}_bottom"), [0.0, 0.0, t / 2.0], [hx, hy, t / 2.0], "fixed");
    s
}

fn v(a: [f64; 3]) -> String {
    format!("{:.5} {:.5} {:.5}", a[0], a[1], a[2])
}
