//! Drafters that ship with the verifiers they were designed for (HeiSD's): the
//! [`RetrievalDrafter`] over a [`crate::RetrievalStore`], and the [`HybridDrafter`] that switches
//! between retrieval and any other drafter. The verifiers themselves live in the crate root's
//! modules; these are proposal sources only.

pub mod hybrid;
pub mod retrieval;

pub use hybrid::{DraftMode, HybridConfig, HybridDrafter};
pub use retrieval::{KeySource, RetrievalConfig, RetrievalDrafter, RetrievalScope, SkipFeature};
