//! The trainer's signatures (Ed25519): on every weights message (Ed25519ph), and on its hello
//! answers. A
//! worker applies only weights that verify against the trainer's public key of its credentials,
//! so no routing of the server's, known or not, can make it drive with weights the trainer did
//! not make.

use async_nats::HeaderMap;
use ed25519_dalek::{Digest, Sha512, Signature, Signer, Verifier};
pub use ed25519_dalek::{SigningKey, VerifyingKey};

use super::proto::HelloReply;

/// The header of a weights message that holds its signature (hex).
pub const SIGNATURE_HEADER: &str = "Rtrl-Signature";

/// The context of a weights signature (Ed25519ph, RFC 8032: the message's SHA-512 signed, so
/// that a weights message of megabytes is hashed once on either side, never copied).
const WEIGHTS_CONTEXT: &[u8] = b"rtrl weights";
/// What a hello signature covers: these bytes, then the answer's.
const HELLO_DOMAIN: &[u8] = b"rtrl hello\0";

fn digest(payload: &[u8]) -> Sha512 {
    Sha512::new().chain_update(payload)
}

/// The signature of a weights message's `payload`, for its [`SIGNATURE_HEADER`].
pub fn sign_weights(key: &SigningKey, payload: &[u8]) -> String {
    let signature = key
        .sign_prehashed(digest(payload), Some(WEIGHTS_CONTEXT))
        .expect("a context of 12 bytes is within Ed25519ph's 255");
    hex::encode(signature.to_bytes())
}

/// Whether `payload` is signed by `key` in `headers`.
pub fn verify_weights(
    key: &VerifyingKey,
    headers: Option<&HeaderMap>,
    payload: &[u8],
) -> Result<(), String> {
    let signature = headers
        .and_then(|h| h.get(SIGNATURE_HEADER))
        .ok_or("no signature: not from the trainer")?;
    let mut bytes = [0; 64];
    hex::decode_to_slice(signature.as_str(), &mut bytes)
        .map_err(|_| "a malformed signature".to_string())?;
    key.verify_prehashed(
        digest(payload),
        Some(WEIGHTS_CONTEXT),
        &Signature::from_bytes(&bytes),
    )
    .map_err(|_| "a signature that does not verify: not the trainer's".to_string())
}

fn hello_message(nonce: &[u8], run: u64, protocol: u32) -> Vec<u8> {
    [
        HELLO_DOMAIN,
        nonce,
        &run.to_le_bytes(),
        &protocol.to_le_bytes(),
    ]
    .concat()
}

/// The signature of a hello answer to `nonce`.
pub fn sign_hello(key: &SigningKey, nonce: &[u8], run: u64, protocol: u32) -> Vec<u8> {
    key.sign(&hello_message(nonce, run, protocol))
        .to_bytes()
        .to_vec()
}

/// Whether `reply` is the trainer's answer to the hello that sent `nonce`.
pub fn verify_hello(key: &VerifyingKey, nonce: &[u8], reply: &HelloReply) -> Result<(), String> {
    let bytes: [u8; 64] = reply
        .signature
        .as_slice()
        .try_into()
        .map_err(|_| "a hello answer without a signature: not from the trainer".to_string())?;
    key.verify(
        &hello_message(nonce, reply.run, reply.protocol),
        &Signature::from_bytes(&bytes),
    )
    .map_err(|_| "a hello answer whose signature does not verify: not the trainer's".to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_verify_only_unchanged_and_under_the_trainers_key() {
        let trainer = SigningKey::from_bytes(&[7; 32]);
        let other = SigningKey::from_bytes(&[8; 32]);
        let payload = b"weights".to_vec();
        let mut headers = HeaderMap::new();
        headers.insert(SIGNATURE_HEADER, sign_weights(&trainer, &payload).as_str());
        let key = trainer.verifying_key();
        assert!(verify_weights(&key, Some(&headers), &payload).is_ok());
        assert!(verify_weights(&key, Some(&headers), b"weighty").is_err());
        assert!(
            verify_weights(&key, None, &payload)
                .unwrap_err()
                .contains("no signature")
        );
        let mut forged = HeaderMap::new();
        forged.insert(SIGNATURE_HEADER, sign_weights(&other, &payload).as_str());
        assert!(verify_weights(&key, Some(&forged), &payload).is_err());
        let mut garbled = HeaderMap::new();
        garbled.insert(SIGNATURE_HEADER, "zz");
        assert!(
            verify_weights(&key, Some(&garbled), &payload)
                .unwrap_err()
                .contains("malformed")
        );
    }

    #[test]
    fn a_hello_answer_verifies_for_its_own_nonce_and_run_only() {
        let trainer = SigningKey::from_bytes(&[7; 32]);
        let key = trainer.verifying_key();
        let reply = HelloReply {
            protocol: 4,
            version: "x".into(),
            run: 99,
            signature: sign_hello(&trainer, b"nonce-1", 99, 4),
        };
        assert!(verify_hello(&key, b"nonce-1", &reply).is_ok());
        assert!(verify_hello(&key, b"nonce-2", &reply).is_err(), "replayed");
        let other_run = HelloReply {
            run: 98,
            ..reply.clone()
        };
        assert!(verify_hello(&key, b"nonce-1", &other_run).is_err());
    }
}
