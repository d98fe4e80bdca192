//! The house rules, read from the repository itself: the layers of the code (`layers.rs`) and
//! the links of the docs (`docs_links.rs`).

mod docs_links;
mod layers;
