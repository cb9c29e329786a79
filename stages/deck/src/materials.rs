//! Material constants (units: mm, N, s, tonne → MPa, tonne/mm³) and where each comes from.
//!
//! DeepCarve (Pak et al. 2024, §V-F) gives no tissue or calcium constants, only that the stent is
//! superelastic Nitinol from Abaqus' built-in model. The values below are the literature values we
//! chose; each carries its source. They are model inputs to be signed off by whoever runs the
//! simulations, not results of this pipeline.

use serde::{Deserialize, Serialize};

/// Isotropic linear elastic constants.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Linear {
    /// Young's modulus (MPa).
    pub e_mpa: f64,
    /// Poisson's ratio.
    pub nu: f64,
}

impl Linear {
    /// Neo-Hookean constants with the same small-strain response: C10 = G/2, D1 = 2/K
    /// (Abaqus' NEO HOOKE strain-energy form U = C10(Ī1 − 3) + (J − 1)²/D1).
    pub fn neo_hooke(self) -> (f64, f64) {
        let g = self.e_mpa / (2.0 * (1.0 + self.nu));
        let k = self.e_mpa / (3.0 * (1.0 - 2.0 * self.nu));
        (g / 2.0, 2.0 / k)
    }
}

/// Tissue constants per role.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TissueMaterials {
    /// Aortic wall: E = 2 MPa, ν = 0.45 — the isotropic small-strain modulus of the aortic root
    /// used in TAVI models (Capelli et al. 2012, Med Biol Eng Comput 50:183–192, "aortic wall
    /// E = 2 MPa"). ν = 0.45 keeps full-integration hexes clear of volumetric locking.
    pub aorta: Linear,
    /// Leaflets: E = 2 MPa, ν = 0.45, same source (isotropic equivalent; the native leaflet is
    /// anisotropic and stiffer circumferentially).
    pub leaflet: Linear,
    /// LV myocardium (passive): E = 0.5 MPa, ν = 0.45 — order of the passive myocardial
    /// stiffness at end-diastolic strains (tens to hundreds of kPa; e.g. Holzapfel & Ogden 2009
    /// fits, Phil Trans R Soc A 367:3445). Only a support here: it carries the LV base ring.
    pub lv: Linear,
    /// Calcification: E = 12.6 MPa, ν = 0.3 (Wang, Sirois & Sun 2012, J Biomech 45:1965–1971,
    /// after Loree et al. 1994; the value the issue names).
    pub calcium: Linear,
}

impl Default for TissueMaterials {
    fn default() -> TissueMaterials {
        TissueMaterials {
            aorta: Linear {
                e_mpa: 2.0,
                nu: 0.45,
            },
            leaflet: Linear {
                e_mpa: 2.0,
                nu: 0.45,
            },
            lv: Linear {
                e_mpa: 0.5,
                nu: 0.45,
            },
            calcium: Linear {
                e_mpa: 12.6,
                nu: 0.3,
            },
        }
    }
}

/// Soft-tissue density 1.1 g/cm³ = 1.1e-9 tonne/mm³ (water-like; needed by Abaqus/Explicit for
/// the mass matrix; value as in most TAVI explicit models, e.g. Capelli et al. 2012).
pub const TISSUE_DENSITY: f64 = 1.1e-9;
/// Calcium density 2.0 g/cm³ (hydroxyapatite-rich deposits are 1.6–2.2 g/cm³; the exact value
/// only affects the explicit stable increment).
pub const CALCIUM_DENSITY: f64 = 2.0e-9;
/// Nitinol density 6.45 g/cm³ (ASTM F2063 nominal for NiTi).
pub const NITINOL_DENSITY: f64 = 6.45e-9;

/// Superelastic Nitinol constants (Auricchio–Taylor model) in the order of the constants of
/// Abaqus' built-in superelastic user material (`*MATERIAL, NAME=ABQ_SUPER_ELASTIC…`,
/// `*USER MATERIAL, CONSTANTS=15 + NA`; Dassault Systèmes, "UMAT for Superelasticity and
/// Plasticity of Shape Memory Alloys"):
/// E_A, ν_A, E_M, ν_M, ε_L, (δσ/δT)_L, σ_tL^S, σ_tL^E (first data line), T0, (δσ/δT)_U, σ_tU^S,
/// σ_tU^E, σ_cL^S, ε_V^L (second data line, followed there by NA, [`NITINOL_ANNEALINGS`]).
/// ε_V^L = ε_L selects the associated flow rule.
///
/// Values: the Nitinol of the CoreValve frame in Morganti et al. 2014 (J Biomech
/// 47:2547–2555, "Simulation of transcatheter aortic valve implantation through
/// patient-specific finite element analysis: two clinical cases"). Stresses in MPa,
/// temperatures in °C, slopes in MPa/°C. T0 = 22 °C is the reference temperature of the
/// transformation stresses; at body temperature ([`BODY_TEMPERATURE_C`]) the plateaus lie
/// (37 − 22) · 6.527 ≈ 98 MPa higher, which is why the deck sets the initial temperature.
pub const NITINOL: [f64; 14] = [
    51700.0, 0.3, 47800.0, 0.3, 0.063, 6.527, 600.0, 670.0, 22.0, 6.527, 288.0, 254.0, 900.0, 0.063,
];

/// Material name of the Nitinol: Abaqus selects its built-in superelastic user material by a
/// material name that starts with `ABQ_SUPER_ELASTIC` (same source as [`NITINOL`]); `_N3D`
/// names the variant we use it for (3-D continuum elements, the frame's C3D8R hexes).
pub const NITINOL_MATERIAL: &str = "ABQ_SUPER_ELASTIC_N3D";

/// Number of annealings NA performed during the analysis (none): the constant after ε_V^L.
pub const NITINOL_ANNEALINGS: u32 = 0;

/// Solution-dependent state variables of the superelastic user material (`*DEPVAR`): 24 for
/// the superelastic-only model (same source as [`NITINOL`]).
pub const NITINOL_DEPVAR: u32 = 24;

/// Body temperature (°C), the initial (and, the analysis having no thermal step, constant)
/// temperature of the frame: `*INITIAL CONDITIONS, TYPE=TEMPERATURE`.
pub const BODY_TEMPERATURE_C: f64 = 37.0;

/// Transformation start stress in tension at `t_c` (°C): σ_tL^S + (δσ/δT)_L · (T − T0).
pub fn nitinol_loading_start_mpa(t_c: f64) -> f64 {
    NITINOL[6] + NITINOL[5] * (t_c - NITINOL[8])
}

/// Mass per unit area of the crimper's surface elements (`*SURFACE SECTION, DENSITY=`,
/// tonne/mm²): 1.56e-9, a 0.2 mm steel sheet (7.8 g/cm³). Every crimper node is
/// displacement-driven in all its degrees of freedom, so this mass only gives Abaqus/Explicit
/// nodes with mass; it stores no energy the frame would feel.
pub const CRIMPER_AREAL_DENSITY: f64 = 1.56e-9;
