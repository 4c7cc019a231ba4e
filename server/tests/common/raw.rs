//! gRPC calls made by hand over HTTP/2, for what no well-behaved client sends: bytes that are
//! not a valid message, a frame that announces more than the limit, a deadline the client does
//! not enforce itself (tonic's and grpcio's clients give up on their own, hiding the server's
//! answer).

use bytes::Bytes;
use tonic::Status;

/// One message in gRPC framing: not compressed, its length, its bytes.
pub fn frame(msg: &[u8]) -> Vec<u8> {
    let mut f = vec![0];
    f.extend((msg.len() as u32).to_be_bytes());
    f.extend(msg);
    f
}

/// A frame header announcing `len` bytes, followed by none of them.
pub fn header_only(len: u32) -> Vec<u8> {
    let mut f = vec![0];
    f.extend(len.to_be_bytes());
    f
}

/// What came back: how many messages, and the final status.
#[derive(Debug)]
pub struct Reply {
    pub messages: usize,
    pub status: Status,
}

/// Calls `path` (e.g. `/skilldiffuser.v1.Policy/Plan`) on the server at `addr`
/// (`http://host:port`) with `body` as the whole request body, sending `grpc-timeout: timeout`
/// if given. `hold` keeps the request open after the body instead of ending it.
pub async fn call(
    addr: &str,
    path: &str,
    body: Vec<u8>,
    timeout: Option<&str>,
    hold: bool,
) -> Reply {
    let tcp = tokio::net::TcpStream::connect(addr.trim_start_matches("http://"))
        .await
        .unwrap();
    let (client, conn) = h2::client::handshake(tcp).await.unwrap();
    tokio::spawn(async move {
        let _ = conn.await;
    });
    let mut client = client.ready().await.unwrap();
    let mut req = http::Request::builder()
        .method("POST")
        .uri(format!("{addr}{path}"))
        .header("content-type", "application/grpc")
        .header("te", "trailers");
    if let Some(t) = timeout {
        req = req.header("grpc-timeout", t);
    }
    let (resp, mut send) = client.send_request(req.body(()).unwrap(), false).unwrap();
    send.send_data(Bytes::from(body), !hold).unwrap();
    let resp = resp.await.unwrap();
    // A reply without messages may carry its status in the headers ("trailers-only").
    if let Some(status) = Status::from_header_map(resp.headers()) {
        return Reply {
            messages: 0,
            status,
        };
    }
    let mut body = resp.into_body();
    let mut data = Vec::new();
    while let Some(chunk) = body.data().await {
        let chunk = chunk.unwrap();
        let _ = body.flow_control().release_capacity(chunk.len());
        data.extend_from_slice(&chunk);
    }
    let trailers = body.trailers().await.unwrap().unwrap_or_default();
    drop(send);
    Reply {
        messages: count_frames(&data),
        status: Status::from_header_map(&trailers).expect("a grpc-status trailer"),
    }
}

fn count_frames(mut data: &[u8]) -> usize {
    let mut n = 0;
    while data.len() >= 5 {
        let len = u32::from_be_bytes(data[1..5].try_into().unwrap()) as usize;
        data = &data[(5 + len).min(data.len())..];
        n += 1;
    }
    n
}
