//! The observation layout (paper, "Observation"): present, past and future blocks.
//!
//! | block | entries | content |
//! |---|---|---|
//! | `x_q` | 3 | x_Q / quad_position_scale |
//! | `rotation` | 9 | R (body to world), row-major |
//! | `x_p` | 3 | x_P / payload_position_scale |
//! | `v_q` | 3 | v_Q / quad_velocity_scale |
//! | `body_rate` | 3 | Ω / body_rate_scale |
//! | `v_p` | 3 | v_P / payload_velocity_scale |
//! | `payload_mass` | 1 | m_P, kg (exact) |
//! | `cable_length` | 1 | l, m (exact) |
//! | `error_x_p`, `error_v_p`, `error_x_q`, `error_v_q` | 3 each | Rᵀ(x − x^d), m and m/s |
//! | `previous_action` | A | the action applied last (after the filter, if any) |
//! | `history_state` | H × 26 | the 26 state entries above for the H previous observations, oldest first |
//! | `history_reference` | H × 12 | (x_Q^d, x_P^d, v_Q^d, v_P^d), normalised like the state, same steps |
//! | `history_action` | H × A | the raw actions before those, oldest first |
//! | `preview_x_p`, `preview_v_p`, `preview_x_q`, `preview_v_q` | F × 3 each | Rᵀ(x − x^d[j]) for the F preview points |
//!
//! The length is `26 + 12 + A + H (38 + A) + 12 F`; the reference profile (A = 3, H = 5, F = 5)
//! gives 306, index for index the reference code's layout. [`ObsLayout`] names every block with
//! its offset so other code, and other languages, can read an observation.

use serde::{Deserialize, Serialize};

/// Entries of the present state block s_t.
pub const STATE_DIM: usize = 26;
/// Entries of the body-frame error block e_t.
pub const ERROR_DIM: usize = 12;
/// Entries of one reference row in the history.
pub const REFERENCE_ROW_DIM: usize = 12;

/// One named, contiguous block of the observation.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ObsBlock {
    /// Block name (stable; part of the snapshot contract).
    pub name: String,
    /// First index.
    pub offset: usize,
    /// Rows (history or preview steps; 1 for present blocks).
    pub rows: usize,
    /// Entries per row.
    pub cols: usize,
}

impl ObsBlock {
    /// Entries in the block.
    pub fn len(&self) -> usize {
        self.rows * self.cols
    }

    /// Whether the block is empty (H = 0).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The index range of the block.
    pub fn range(&self) -> std::ops::Range<usize> {
        self.offset..self.offset + self.len()
    }
}

/// The observation's blocks, in order, and its length.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ObsLayout {
    /// History length H.
    pub history: usize,
    /// Preview length F.
    pub preview: usize,
    /// Action entries A.
    pub action_dim: usize,
    /// Total entries.
    pub dim: usize,
    /// The blocks, contiguous and in order.
    pub blocks: Vec<ObsBlock>,
}

/// `(H <history>, F <preview>, A <action entries>)`, as error messages name a layout.
impl std::fmt::Display for ObsLayout {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "(H {}, F {}, A {})",
            self.history, self.preview, self.action_dim
        )
    }
}

impl ObsLayout {
    /// [`Self::new`] for sizes read from outside (a file, the network): `None` past the
    /// configuration's bounds (history ≤ [`crate::MAX_HISTORY`], preview ≤
    /// [`crate::MAX_PREVIEW`], 1 ≤ action_dim ≤ [`crate::MAX_ACTION_DIM`]), where the block
    /// arithmetic could overflow.
    pub fn checked(h: usize, f: usize, action_dim: usize) -> Option<Self> {
        (h <= crate::MAX_HISTORY
            && f <= crate::MAX_PREVIEW
            && (1..=crate::MAX_ACTION_DIM).contains(&action_dim))
        .then(|| Self::new(h, f, action_dim))
    }

    /// The layout for history `h`, preview `f` and `action_dim` entries per action.
    pub fn new(h: usize, f: usize, action_dim: usize) -> Self {
        let spec: [(&str, usize, usize); 20] = [
            ("x_q", 1, 3),
            ("rotation", 1, 9),
            ("x_p", 1, 3),
            ("v_q", 1, 3),
            ("body_rate", 1, 3),
            ("v_p", 1, 3),
            ("payload_mass", 1, 1),
            ("cable_length", 1, 1),
            ("error_x_p", 1, 3),
            ("error_v_p", 1, 3),
            ("error_x_q", 1, 3),
            ("error_v_q", 1, 3),
            ("previous_action", 1, action_dim),
            ("history_state", h, STATE_DIM),
            ("history_reference", h, REFERENCE_ROW_DIM),
            ("history_action", h, action_dim),
            ("preview_x_p", f, 3),
            ("preview_v_p", f, 3),
            ("preview_x_q", f, 3),
            ("preview_v_q", f, 3),
        ];
        let mut offset = 0;
        let blocks = spec
            .iter()
            .map(|&(name, rows, cols)| {
                let b = ObsBlock {
                    name: name.to_owned(),
                    offset,
                    rows,
                    cols,
                };
                offset += rows * cols;
                b
            })
            .collect();
        Self {
            history: h,
            preview: f,
            action_dim,
            dim: offset,
            blocks,
        }
    }

    /// The closed-form length `26 + 12 + A + H (38 + A) + 12 F`.
    pub fn formula(h: usize, f: usize, action_dim: usize) -> usize {
        STATE_DIM
            + ERROR_DIM
            + action_dim
            + h * (STATE_DIM + REFERENCE_ROW_DIM + action_dim)
            + 12 * f
    }

    /// The block called `name`.
    pub fn block(&self, name: &str) -> Option<&ObsBlock> {
        self.blocks.iter().find(|b| b.name == name)
    }

    /// The present blocks (everything before the history): the encoder-free part of the
    /// paper's network input.
    pub fn present_len(&self) -> usize {
        STATE_DIM + ERROR_DIM + self.action_dim
    }

    /// Entries of the history blocks together.
    pub fn history_len(&self) -> usize {
        self.history * (STATE_DIM + REFERENCE_ROW_DIM + self.action_dim)
    }

    /// Entries of the preview blocks together.
    pub fn preview_len(&self) -> usize {
        12 * self.preview
    }

    /// Writes into `out` what an environment with history `h` ≤ [`Self::history`] (the same
    /// preview and action) observes at the step where one laid out as `self` observed `obs`:
    /// the present and preview blocks as they are, and of each history block its `h` newest
    /// rows (the rows are oldest first, so its last `h`). `None`, with `out` untouched, for
    /// an `obs` of another length or an `h` past [`Self::history`].
    ///
    /// For `h` ≥ 1 this is the other environment's observation to the bit, given the same
    /// seed and actions (`common/tests/env_observation.rs`). At `h` = 0 it is this flight's
    /// observation without history; an environment built with no history would fly another:
    /// it skips the first extra measurement an environment with history takes, so its random
    /// stream (sensor noise, delays, pushes) runs apart.
    pub fn project_history(&self, obs: &[f32], h: usize, out: &mut Vec<f32>) -> Option<()> {
        if obs.len() != self.dim || h > self.history {
            return None;
        }
        out.clear();
        out.reserve(Self::formula(h, self.preview, self.action_dim));
        for b in &self.blocks {
            let block = &obs[b.range()];
            if b.name.starts_with("history_") {
                // A layout whose blocks disagree with its own `history` (one read from
                // outside) is refused, not sliced past its end.
                let skip = b.rows.checked_sub(h)? * b.cols;
                out.extend_from_slice(block.get(skip..)?);
            } else {
                out.extend_from_slice(block);
            }
        }
        Some(())
    }

    /// The name of entry `index`, as `block[row][col]` (`block[col]` for one-row blocks).
    pub fn entry_name(&self, index: usize) -> Option<String> {
        let b = self.blocks.iter().find(|b| b.range().contains(&index))?;
        let k = index - b.offset;
        Some(if b.rows == 1 {
            format!("{}[{}]", b.name, k)
        } else {
            format!("{}[{}][{}]", b.name, k / b.cols, k % b.cols)
        })
    }
}
